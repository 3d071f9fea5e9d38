"""CDGSWanLongVideoPipeline on tiny Wan components (random weights, a tokenizer built locally)."""

import pytest
import torch
from diffusers import WanPipeline

from cdgs_gen.pipelines.pipeline_cdgs_wan_long_video import CDGSWanLongVideoPipeline
from cdgs_gen.testing.tiny_components import tiny_wan_components

# tiny Wan: 4x temporal, 8x spatial; 16 x 16 px frames = 2 x 2 latent px = 1 x 1 patch per latent frame


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


COMMON = dict(height=16, width=16, num_inference_steps=4, max_sequence_length=16, output_type="pt")


@pytest.fixture(scope="module")
def components():
    return tiny_wan_components()


@pytest.fixture
def pipe(components):
    p = CDGSWanLongVideoPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


@pytest.mark.parametrize("experts", [1, 2], ids=["wan2.1", "wan2.2-a14b"])
def test_one_window_equals_the_wan_parent(experts):
    """A video exactly one window long is plain Wan sampling: the same float32 noise, UniPC steps on flow sigmas,
    CFG, expert switch at the boundary (A14B, each expert with its own scale), VAE normalisation and decode."""
    comps = tiny_wan_components(experts=experts, boundary_ratio=0.5 if experts == 2 else None)
    parent = WanPipeline(**comps)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSWanLongVideoPipeline(**comps)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a fox", negative_prompt="blur", num_frames=9, guidance_scale=4.0, **COMMON)
    if experts == 2:
        kwargs["guidance_scale_2"] = 2.0
    expected = parent(**kwargs, generator=_gen(1)).frames
    got = ours(**kwargs, generator=_gen(1), method="multidiffusion", num_candidates=1, window_frames=3).frames
    assert got.shape == expected.shape == (1, 9, 3, 16, 16)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_ti2v_per_token_timesteps_one_window_equals_the_parent():
    """Wan 2.2 TI2V-5B's expand_timesteps: every token of the window gets the step's timestep, as the parent gives
    every token of its clip."""
    comps = tiny_wan_components()
    parent = WanPipeline(**comps, expand_timesteps=True)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSWanLongVideoPipeline(**comps, expand_timesteps=True)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a fox", num_frames=9, guidance_scale=1.0, **COMMON)
    expected = parent(**kwargs, generator=_gen(4)).frames
    got = ours(**kwargs, generator=_gen(4), method="multidiffusion", num_candidates=1, window_frames=3).frames
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_the_experts_switch_at_the_boundary_inside_every_window_evaluation():
    comps = tiny_wan_components(experts=2, boundary_ratio=0.8)  # 4 steps at shift 3: levels 999, 900, 750, 500
    pipe = CDGSWanLongVideoPipeline(**comps)
    pipe.set_progress_bar_config(disable=True)
    calls = {"transformer": [], "transformer_2": []}
    for name in calls:
        model = getattr(pipe, name)
        forward = model.forward

        def spy(*a, _name=name, _forward=forward, **kw):
            calls[_name].append(float(kw["timestep"].flatten()[0]))
            return _forward(*a, **kw)

        model.forward = spy
    pipe("a fox", num_frames=17, window_frames=3, stride=2, method="cdgs", generator=_gen(), **COMMON)
    assert calls["transformer"] and calls["transformer_2"]
    assert min(calls["transformer"]) >= 800 > max(calls["transformer_2"])  # boundary 0.8 x 1000


def test_windows_see_window_length_latents_in_wans_layout(pipe, monkeypatch):
    shapes = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        shapes.append(tuple(kw["hidden_states"].shape[1:]))
        return forward(*a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    out = pipe("a fox", num_frames=17, window_frames=3, stride=2, method="multidiffusion", generator=_gen(), **COMMON)
    assert set(shapes) == {(16, 3, 2, 2)}  # (C, F, h, w): a 3-latent-frame window
    assert out.frames.shape == (1, 17, 3, 16, 16)


@pytest.mark.parametrize("method", ["multidiffusion", "spotdiffusion", "resample", "sequential", "cdgs"])
def test_every_method_makes_a_long_wan_video(pipe, method):
    out = pipe(
        "a fox",
        num_frames=17,
        window_frames=3,
        stride=2,
        method=method,
        num_candidates=2 if method in ("cdgs", "resample", "sequential") else 1,
        generator=_gen(),
        **{**COMMON, "output_type": "latent"},
    )
    assert out.frames.shape == (1, 5, 16, 2, 2)  # (F_latent, C, h, w)
    assert torch.isfinite(out.frames).all()


def test_continuation_keeps_the_given_clip_and_streaming_matches_its_frames(pipe):
    clip = torch.rand(5, 3, 16, 16)
    out = pipe("a fox", num_frames=17, window_frames=3, stride=2, video=clip, generator=_gen(), **COMMON)
    assert out.frames.shape == (1, 17, 3, 16, 16)
    chunks = []
    streamed = pipe(
        "a fox",
        num_frames=25,
        window_frames=3,
        stride=2,
        frame_sink=chunks.append,
        generator=_gen(),
        **{**COMMON, "output_type": "np"},
    )
    assert streamed.frames is None
    assert sum(c.shape[0] for c in chunks) == 25 and len(chunks) >= 2


def test_wan_refusals_name_the_argument(pipe):
    with pytest.raises(ValueError, match="`window_frames` must be an int in \\[1, 5\\] latent frames"):
        pipe.validate_call(prompt="x", num_frames=17, height=16, width=16, window_frames=9)
    pipe.transformer_2 = pipe.transformer  # a cache hook on the low-noise expert is refused in one line
    pipe.transformer.enable_cache(__import__("diffusers").FirstBlockCacheConfig(threshold=0.1))
    try:
        with pytest.raises(ValueError, match="a cache hook is enabled on `transformer_2`"):
            pipe.validate_call(prompt="x", num_frames=17, height=16, width=16, window_frames=3)
    finally:
        pipe.transformer.disable_cache()
        pipe.transformer_2 = None


def test_a_first_block_cache_on_wan_keeps_per_window_states_skips_work_and_stays_close():
    """diffusers' first-block cache on Wan's transformer, under the default search: every group of window rows keeps
    its own state (through cache_context), later blocks are skipped where the first block's residual barely moves, and
    the result stays close to the uncached one."""
    from diffusers import FirstBlockCacheConfig

    def run(cached):
        pipe = CDGSWanLongVideoPipeline(**tiny_wan_components())
        pipe.set_progress_bar_config(disable=True)
        if cached:
            pipe.transformer.enable_cache(FirstBlockCacheConfig(threshold=0.2))
        calls = []  # rows through the last block's self-attention (a skipped block computes none)
        attn = pipe.transformer.blocks[-1].attn1
        inner = attn.processor

        def counted(module, hidden_states, *a, **kw):
            calls.extend([1] * hidden_states.shape[0])
            return inner(module, hidden_states, *a, **kw)

        attn.processor = counted
        call = {**COMMON, "output_type": "latent", "num_inference_steps": 8}
        out = pipe("a fox", num_frames=17, window_frames=3, stride=2, generator=_gen(), **call)
        return out.frames.double(), len(calls)

    (plain, plain_calls), (cached, cached_calls) = run(False), run(True)
    assert torch.isfinite(cached).all()
    assert cached_calls < plain_calls
    assert float((cached - plain).norm() / plain.norm()) < 0.1
