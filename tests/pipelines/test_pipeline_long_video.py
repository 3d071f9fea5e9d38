import math

import pytest
import torch
from diffusers import CogVideoXDPMScheduler, CogVideoXPipeline, EulerDiscreteScheduler

from cdgs_gen import CDGSConfig
from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline, dynamic_guidance_scale
from cdgs_gen.testing.tiny_components import tiny_cogvideox_components

# tiny CogVideoX: native clip 9 frames = 3 latent frames; 33 frames = 9 latent frames -> windows of 3 at stride 2: 4


def _pipe(style="2b", scheduler=None):
    comps = tiny_cogvideox_components(style=style)
    if scheduler is not None:
        comps["scheduler"] = scheduler.from_config(comps["scheduler"].config)
    pipe = CDGSLongVideoPipeline(**comps)
    pipe.set_progress_bar_config(disable=True)
    return pipe


@pytest.fixture(scope="module")
def pipe():
    return _pipe()


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


FAST = dict(height=64, width=64, num_inference_steps=3, max_sequence_length=16, output_type="latent")


def test_one_window_equals_the_cogvideox_parent():
    comps = tiny_cogvideox_components()
    parent = CogVideoXPipeline(**comps)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSLongVideoPipeline(**comps)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a fox", num_frames=9, **FAST, guidance_scale=6.0)
    expected = parent(**kwargs, generator=_gen(4)).frames
    got = ours(**kwargs, generator=_gen(4), method="multidiffusion", num_candidates=1).frames
    assert got.shape == expected.shape == (1, 3, 4, 8, 8)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


@pytest.mark.parametrize("method", ["multidiffusion", "resample", "cdgs"])
def test_every_method_makes_a_long_video_from_overlapping_windows(pipe, method):
    out = pipe(
        "a dog runs",
        num_frames=33,
        **FAST,
        method=method,
        num_candidates=3,
        num_videos_per_prompt=2,
        stride=2,
        generator=_gen(),
        **({} if method == "multidiffusion" else {"max_resample": 2}),  # multidiffusion refuses it: no effect
        # cdgs: the curvature's default as it runs from 24 steps (inversion_steps set), not the short schedule's
        **({"search": CDGSConfig(inversion_steps=4)} if method == "cdgs" else {}),
    )
    assert out.frames.shape == (2, 9, 4, 8, 8)
    assert out.scores.shape == (1, 2) and (out.scores[:, 1:] >= out.scores[:, :-1]).all()
    if method != "cdgs":  # 4 windows (starts 0, 2, 4, 6) x 3 candidates per model pass
        assert out.window_evaluations["sample"] % (4 * 3) == 0
    else:  # the harmonisation pass renders best first: each render 7 windows at stride 1 x U = 2 per pass step
        kwargs = dict(num_frames=33, **FAST, method=method, num_candidates=3, num_videos_per_prompt=2, stride=2)
        best_first = dict(inversion_steps=4)
        runs = {
            t: pipe(
                "a dog runs",
                **kwargs,
                max_resample=2,
                generator=_gen(),
                search=CDGSConfig(harmonize_tolerance=t, **best_first),
            )
            for t in (math.inf, 0.0)  # the two outputs alone; every candidate
        }
        steps = FAST["num_inference_steps"]
        per_render = 7 * 2 * (steps - round(0.8 * steps))
        outputs_alone, every_one = (runs[t].window_evaluations["sample"] for t in (math.inf, 0.0))
        assert every_one - outputs_alone == per_render  # the third candidate: one render more
        assert out.window_evaluations["sample"] in (outputs_alone, every_one)


@pytest.mark.parametrize("style", ["5b", "1.5"])
def test_rotary_transformers_run_with_window_sized_embeddings(style):
    pipe = _pipe(style)
    native = pipe.native_latent_frames()
    assert native == (3 if style == "5b" else 4)  # 1.5: 13 frames -> 4 latent frames, a multiple of patch_size_t
    latent_frames = 3 * native  # three native clips long: several overlapping windows
    out = pipe(
        "a bird",
        num_frames=4 * (latent_frames - 1) + 1,
        **FAST,
        method="resample",
        num_candidates=1,
        max_resample=2,
        generator=_gen(),
        return_history=True,
    )
    assert out.frames.shape[1] == latent_frames
    assert torch.isfinite(out.frames).all()
    windows = len(range(0, latent_frames - native + 1, -(-native // 2)))
    assert out.window_evaluations["sample"] == windows * sum(r.resample for r in out.history)


def test_patch_size_t_requires_window_multiple():
    pipe = _pipe("1.5")
    with pytest.raises(ValueError, match="patch_size_t"):
        pipe("a bird", num_frames=33, **FAST, window_frames=3)


def test_decoded_frames_have_the_requested_length(pipe):
    out = pipe(
        "a cat",
        num_frames=33,
        height=64,
        width=64,
        num_inference_steps=2,
        max_sequence_length=16,
        output_type="np",
        method="multidiffusion",
        num_candidates=1,
        generator=_gen(),
    )
    assert out.frames.shape == (1, 33, 64, 64, 3)
    pil = pipe(
        "a cat",
        num_frames=17,
        height=64,
        width=64,
        num_inference_steps=2,
        max_sequence_length=16,
        method="multidiffusion",
        num_candidates=1,
        generator=_gen(),
    ).frames
    assert len(pil) == 1 and len(pil[0]) == 17 and pil[0][0].size == (64, 64)


def test_same_seed_same_video(pipe):
    a = pipe("a horse", num_frames=25, **FAST, method="cdgs", num_candidates=2, max_resample=2, generator=_gen(1))
    b = pipe("a horse", num_frames=25, **FAST, method="cdgs", num_candidates=2, max_resample=2, generator=_gen(1))
    assert torch.equal(a.frames, b.frames)


def test_prompt_schedule_changes_only_late_windows(pipe):
    """Two prompts along 13 latent frames (windows of 3 at stride 2); changing the second leaves frame 0 alone
    after one step (frame 0 is only in the first window, whose centre is before the first prompt's centre)."""
    kwargs = dict(
        num_frames=49,
        **{**FAST, "num_inference_steps": 1},
        method="multidiffusion",
        num_candidates=1,
        stride=2,
        prompt_layout="time",
    )
    a = pipe(["a calm sea", "a storm"], generator=_gen(), **kwargs).frames
    b = pipe(["a calm sea", "a forest"], generator=_gen(), **kwargs).frames
    assert torch.equal(a[:, :2], b[:, :2])
    assert (a[:, -2:] - b[:, -2:]).abs().max() > 1e-4


def test_first_latent_weight_changes_only_mid_video_window_starts(pipe):
    common = dict(
        num_frames=33, **{**FAST, "num_inference_steps": 1}, method="multidiffusion", num_candidates=1, stride=2
    )
    plain = pipe("a car", generator=_gen(), first_latent_weight=1.0, **common).frames
    weighted = pipe("a car", generator=_gen(), first_latent_weight=0.1, **common).frames
    changed = (plain - weighted).flatten(2).abs().amax(-1)[0]
    # windows start at 0, 2, 4, 6: frames 2, 4, 6 are first latents of mid-video windows; 0, 1, 3, 5, 7, 8 are not
    assert (changed[[2, 4, 6]] > 1e-6).all()
    assert torch.all(changed[[0, 1, 3, 5, 7, 8]] == 0)


def test_dynamic_cfg_uses_the_step_index(pipe):
    assert dynamic_guidance_scale(6.0, 0, 30) == 1.0
    assert dynamic_guidance_scale(6.0, 29, 30) > dynamic_guidance_scale(6.0, 15, 30) > 1.0
    seen = []

    def callback(p, i, t, kwargs):
        seen.append(p.guidance_scale)
        return {}

    pipe(
        "a fox",
        num_frames=9,
        **FAST,
        method="multidiffusion",
        num_candidates=1,
        use_dynamic_cfg=True,
        callback_on_step_end=callback,
        generator=_gen(),
    )
    assert seen == [dynamic_guidance_scale(6.0, i, 3) for i in range(3)]


def test_dynamic_cfg_combines_each_step_at_its_scale_by_hand(pipe):
    """One window: every step's latents are the scheduler's step from the transformer's two branches combined by
    hand at that step's dynamic scale (computed in the predictor from the level)."""
    calls, seen = [], {}

    def record(module, args, kwargs, output):
        calls.append((kwargs["hidden_states"].clone(), output[0].float()))

    def callback(p, i, t, kwargs):
        seen[i] = kwargs["latents"].clone()
        return {}

    handle = pipe.transformer.register_forward_hook(record, with_kwargs=True)
    try:
        pipe(
            "a fox",
            num_frames=9,
            **FAST,
            guidance_scale=6.0,
            use_dynamic_cfg=True,
            method="multidiffusion",
            num_candidates=1,
            callback_on_step_end=callback,
            generator=_gen(),
        )
    finally:
        handle.remove()
    scheduler = type(pipe.scheduler).from_config(pipe.scheduler.config)
    scheduler.set_timesteps(3)
    assert len(calls) == 3
    scales = [dynamic_guidance_scale(6.0, i, 3) for i in range(3)]
    assert len(set(scales)) == 3  # three different scales: the check below tells them apart
    for i, (hidden, out) in enumerate(calls):
        u, c = out.chunk(2)
        x = hidden.chunk(2)[0].float()
        expected = scheduler.step(u + scales[i] * (c - u), scheduler.timesteps[i], x, return_dict=False)[0]
        assert torch.allclose(seen[i], expected, atol=1e-5), i


def test_dynamic_cfg_under_the_default_search_follows_every_window_s_steps(pipe):
    """The default (sequential cdgs, harmonisation pass): the callback sees each step's dynamic scale at every step
    of every window and of the pass, and the output differs from the fixed scale's."""
    seen = []

    def callback(p, i, t, kwargs):
        seen.append((i, p.guidance_scale))
        return {}

    kwargs = dict(num_frames=33, **FAST, guidance_scale=6.0, stride=2, generator=None)
    dynamic = pipe("a fox", **{**kwargs, "generator": _gen()}, use_dynamic_cfg=True, callback_on_step_end=callback)
    fixed = pipe("a fox", **{**kwargs, "generator": _gen()})
    assert len(seen) > 3 and len({i for i, _ in seen}) == 3  # several windows' schedules, steps 0..2 each
    assert all(scale == dynamic_guidance_scale(6.0, i, 3) for i, scale in seen)
    assert not torch.allclose(dynamic.frames, fixed.frames)


def test_cogvideox_dpm_scheduler_runs_with_resampling():
    pipe = _pipe(scheduler=CogVideoXDPMScheduler)
    out = pipe("a tree", num_frames=17, **FAST, method="cdgs", num_candidates=2, max_resample=2, generator=_gen())
    assert out.frames.shape == (1, 5, 4, 8, 8) and torch.isfinite(out.frames).all()


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(num_frames=33, window_frames=12), "window_frames"),
        (dict(num_frames=33, stride=0), "stride"),
        (dict(num_frames=33, stride=4), "stride"),
        (dict(num_frames=33, method="syncdiffusion"), "method"),
        (dict(num_frames=33, num_candidates=1, num_videos_per_prompt=2), "num_videos_per_prompt"),
        (dict(num_frames=33, first_latent_weight=0.0), "first_latent_weight"),
        (dict(num_frames=33, prompt_layout="time"), "prompt_layout"),
    ],
)
def test_bad_inputs_raise_clear_errors(pipe, kwargs, match):
    with pytest.raises(ValueError, match=match):
        pipe("a sea", **{**FAST, **kwargs})


def test_unsupported_scheduler_is_refused():
    pipe = _pipe(scheduler=EulerDiscreteScheduler)
    with pytest.raises(ValueError, match="CogVideoXDDIMScheduler"):
        pipe("a sea", num_frames=17, **FAST)


def test_interrupt_and_return_dict_follow_the_cogvideox_parent(pipe):
    calls = []

    def stop_at_once(p, i, t, tensors):
        calls.append(i)
        p._interrupt = True
        return tensors

    kwargs = dict(prompt="a fox", num_frames=33, **FAST, method="multidiffusion", generator=_gen())
    full = pipe(**kwargs).window_evaluations["sample"]
    cut = pipe(**kwargs, callback_on_step_end=stop_at_once).window_evaluations["sample"]
    assert calls == [0] and cut * 3 == full  # one of three steps ran
    out = pipe(**kwargs, return_dict=False)
    assert isinstance(out, tuple) and len(out) == 1 and out[0].shape[0] == 1


def test_eta_on_the_noise_free_cogvideox_ddim_step_is_refused(pipe):
    from diffusers import CogVideoXDDIMScheduler

    assert isinstance(pipe.scheduler, CogVideoXDDIMScheduler)
    with pytest.raises(ValueError, match="eta"):
        pipe(prompt="a fox", num_frames=33, **FAST, eta=0.5)
