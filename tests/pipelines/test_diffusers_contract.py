"""The project's own equivalents of diffusers' pipeline tester mixins (PipelineTesterMixin, PipelineLatentTesterMixin,
PipelineFromPipeTesterMixin, SDFunctionTesterMixin), run on every CDGS pipeline with tiny random components.

Each check states the behaviour diffusers' mixin pins down and asserts it on our pipelines, under ``method="cdgs"``
(the default) unless the check is about something else.
"""

import functools
import inspect
import io

import numpy as np
import pytest
import torch
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback, SDCFGCutoffCallback, SDXLCFGCutoffCallback
from pipeline_kinds import KINDS, PANORAMA, kind_params  # noqa: E402  (tests/ is on the path, as for helpers)

from cdgs_gen import CDGSConfig
from cdgs_gen.few_steps import at_steps


@pytest.fixture(params=kind_params())
def kind(request):
    return KINDS[request.param]


@pytest.fixture
def pipe(kind, tmp_path):
    return kind.pipe(tmp_path)


def _as_array(x):
    return np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)


def _max_diff(a, b):
    return float(np.abs(_as_array(a) - _as_array(b)).max())


# -- PipelineTesterMixin ----------------------------------------------------------------------------------------------


def test_call_signature_has_the_parameters_diffusers_requires(kind):
    """diffusers' params / batch_params / required_optional_params are keywords of ``__call__``, but for those the
    parent lacks too (FLUX.2 [klein] has no negative prompt: its negative is the empty prompt)."""
    names = set(inspect.signature(kind.cls.__call__).parameters)
    parent = set(inspect.signature(kind.parent.__call__).parameters)
    required = {
        "prompt",
        "negative_prompt",
        "height",
        "width",
        "num_inference_steps",
        "guidance_scale",
        "generator",
        "latents",
        "prompt_embeds",
        "negative_prompt_embeds",
        "output_type",
        "return_dict",
        "callback_on_step_end",
        "callback_on_step_end_tensor_inputs",
        kind.per_prompt,
    }
    assert required - names <= required - parent, required - names


def test_components_function(kind, tmp_path):
    """``pipe.components`` gives back every component the pipeline was built with (and nothing else)."""
    comps = kind.components(tmp_path)
    pipe = kind.pipe(tmp_path, comps)
    init = {k for k, v in comps.items() if not isinstance(v, (bool, str, int, float))}
    assert set(pipe.components) == init
    for name in init:
        assert pipe.components[name] is comps[name]


def test_save_load_local(kind, pipe, tmp_path):
    """save_pretrained -> from_pretrained gives the same output."""
    expected = kind.images(pipe(**kind.inputs()))
    pipe.save_pretrained(tmp_path / "saved")
    loaded = kind.cls.from_pretrained(tmp_path / "saved", **kind.extra)
    loaded.set_progress_bar_config(disable=True)
    got = kind.images(loaded(**kind.inputs()))
    assert _max_diff(got, expected) < 1e-4


def test_save_load_optional_components(kind, pipe, tmp_path):
    """Optional components set to None stay None through save / load, and the output is the same (SDXL's optional
    first text encoder is kept: the call encodes a prompt)."""
    optional = [
        name
        for name in pipe._optional_components
        if getattr(pipe, name, None) is not None
        and not name.startswith(("text_encoder", "tokenizer"))
        and name != "transformer"  # WanPipeline's: optional there (a low-noise-only pair), needed here
    ]
    for name in optional:
        setattr(pipe, name, None)
    expected = kind.images(pipe(**kind.inputs()))
    pipe.save_pretrained(tmp_path / "saved")
    loaded = kind.cls.from_pretrained(tmp_path / "saved", **kind.extra)
    loaded.set_progress_bar_config(disable=True)
    for name in pipe._optional_components:
        if getattr(pipe, name, None) is None:
            assert getattr(loaded, name, None) is None, name
    assert _max_diff(kind.images(loaded(**kind.inputs())), expected) < 1e-4


def test_dict_tuple_outputs_equivalent(kind, pipe):
    """``return_dict=False`` gives the parent's tuple (SD / SDXL: images and NSFW flags; FLUX, CogVideoX: the images
    alone); its first element equals the output object's images."""
    out = pipe(**kind.inputs())
    tup = pipe(**kind.inputs(), return_dict=False)
    assert isinstance(tup, tuple)
    assert len(tup) == (2 if kind.name in PANORAMA else 1)
    assert _max_diff(tup[0], kind.images(out)) == 0


def test_inference_batch_single_identical(kind, pipe):
    """Under cdgs, a batch of prompts with one generator per output gives each prompt what it gets alone."""
    prompts = ["a canyon", "a snowy forest", "a harbour at dusk"]
    base = kind.inputs()
    base.pop("prompt")
    batch = pipe(prompt=prompts, **{**base, "generator": [torch.Generator().manual_seed(s) for s in (0, 1, 2)]})
    for k, prompt in enumerate(prompts):
        alone = pipe(prompt=prompt, **{**base, "generator": torch.Generator().manual_seed(k)})
        assert _max_diff(kind.images(batch)[k], kind.images(alone)[0]) < 1e-4, prompt


@pytest.mark.parametrize("batch_size", [1, 2, 3])
def test_inference_batch_consistent(kind, pipe, batch_size):
    """Batches of every size give batch x per-prompt outputs, every one finite; prompts of different lengths mix."""
    prompts = ["a canyon", "a very long prompt about a snowy forest under a pale sky", "x"][:batch_size]
    base = kind.inputs(num_inference_steps=3)
    base.pop("prompt")
    out = kind.images(pipe(prompt=prompts, **base, **{kind.per_prompt: 2}))
    assert len(out) == 2 * batch_size
    assert np.isfinite(_as_array(out)).all()


@pytest.mark.parametrize("batch_size,per_prompt", [(1, 1), (1, 2), (2, 1), (2, 2)])
def test_num_images_per_prompt(kind, pipe, batch_size, per_prompt):
    base = kind.inputs(num_inference_steps=3)
    base["prompt"] = [base["prompt"]] * batch_size
    out = kind.images(pipe(**base, **{kind.per_prompt: per_prompt}))
    assert len(out) == batch_size * per_prompt


def test_callback_inputs(kind, pipe):
    """Every advertised tensor input is given to the callback when asked for, and only those asked for; a name the
    pipeline does not advertise is refused by ``check_inputs``."""
    names = list(pipe._callback_tensor_inputs)
    seen = []

    def callback(p, i, t, kwargs):
        seen.append(set(kwargs))
        for name in names:
            assert kwargs[name] is not None, name
        return kwargs

    pipe(**kind.inputs(num_inference_steps=3), callback_on_step_end=callback, callback_on_step_end_tensor_inputs=names)
    assert seen and all(s == set(names) for s in seen)
    with pytest.raises(ValueError, match="callback_on_step_end_tensor_inputs"):
        pipe(**kind.inputs(), callback_on_step_end=callback, callback_on_step_end_tensor_inputs=["not_a_tensor"])


def test_check_inputs_is_the_parents_with_the_calls_arguments(kind, pipe, monkeypatch):
    """A family file declares no ``check_inputs``: the body's is the parent's, with its signature, and a call hands it
    the call's own arguments by the parent's names before any CDGS check (Z-Image's parent has none to call)."""
    assert "check_inputs" not in vars(type(pipe))
    owner = kind.parent
    parent = getattr(owner, "check_inputs", None)
    if parent is None:
        assert kind.name == "zimage"
        return
    seen = {}

    @functools.wraps(parent)
    def spy(self, *args, **kwargs):
        seen.update(inspect.signature(parent).bind(self, *args, **kwargs).arguments)
        return parent(self, *args, **kwargs)

    monkeypatch.setattr(owner, "check_inputs", spy)
    call = kind.inputs(num_inference_steps=2, output_type="latent")
    pipe(**call)
    assert seen["prompt"] == call["prompt"]
    sizes = [n for n in ("height", "width") if n in call]
    assert sizes and all(seen[n] == call[n] for n in sizes)
    assert set(seen) == set(inspect.signature(parent).parameters)  # every one of the parent's names, none other


def test_callback_can_zero_the_latents_on_the_last_step(kind, pipe):
    """diffusers' ``test_callback_inputs``: latents the callback returns replace the pipeline's."""
    calls = []

    def callback(p, i, t, kwargs):
        calls.append(i)
        if i == p.num_timesteps - 1:
            kwargs["latents"] = torch.zeros_like(kwargs["latents"])
        return kwargs

    out = pipe(
        **kind.inputs(output_type="latent", method="multidiffusion", num_candidates=1), callback_on_step_end=callback
    )
    assert calls
    assert torch.equal(kind.images(out), kind.returned(pipe, torch.zeros_like(kind.images(out))))


# -- callbacks under the default search (sequential windows, then the harmonisation pass) ---------------------------


def _schedule_runs(steps, n):
    """Splits the step indices a callback saw into runs of the schedule (a run restarts where ``i`` does not grow)."""
    runs = [[steps[0]]]
    for i in steps[1:]:
        if i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


def test_callback_cfg_under_the_default_search(kind, pipe):
    """diffusers' ``test_callback_cfg`` under ``method="cdgs"``: a callback adding 1 to the guidance scale at every
    step leaves ``guidance_scale + num_timesteps``; it is called at every step of every window with the real ``i``
    and ``t``, then at the harmonisation pass's steps."""
    calls = []

    def callback_increase_guidance(p, i, t, kwargs):
        calls.append((i, float(t)))
        p._guidance_scale += 1.0
        return kwargs

    out = pipe(
        **kind.inputs(guidance_scale=2.0),
        callback_on_step_end=callback_increase_guidance,
        callback_on_step_end_tensor_inputs=pipe._callback_tensor_inputs,
    )
    assert kind.images(out) is not None
    n = pipe.num_timesteps
    assert n == len(pipe.scheduler.timesteps) == kind.inputs()["num_inference_steps"]
    assert pipe.guidance_scale == 2.0 + n
    runs = _schedule_runs([i for i, _ in calls], n)
    level = CDGSConfig().harmonize_level(n)
    assert len(runs) >= 3  # two windows at least, then the pass
    assert all(run == list(range(n)) for run in runs[:-1])
    assert runs[-1] == list(range(level, n))
    timesteps = [float(t) for t in pipe.scheduler.timesteps]
    assert [t for _, t in calls] == [timesteps[i] for i, _ in calls]


def test_callback_zeroing_the_last_step_zeroes_the_default_output(kind, pipe):
    """diffusers' ``test_callback_inputs`` (its last part) under ``method="cdgs"``: latents returned at
    ``i == num_timesteps - 1`` are the output."""

    def callback_inputs_change_tensor(p, i, t, kwargs):
        if i == p.num_timesteps - 1:
            kwargs["latents"] = torch.zeros_like(kwargs["latents"])
        return kwargs

    out = pipe(
        **kind.inputs(output_type="latent"),
        callback_on_step_end=callback_inputs_change_tensor,
        callback_on_step_end_tensor_inputs=pipe._callback_tensor_inputs,
    )
    assert torch.equal(kind.images(out), kind.returned(pipe, torch.zeros_like(kind.images(out))))


def test_callback_latents_are_the_canvas_and_an_unchanged_return_changes_nothing(kind, pipe):
    """Under the sequential composition the callback's ``latents`` is the whole canvas (every candidate) at the
    sequence's steps, then the rows the harmonisation pass renders (each prompt's output, the parent's batch; a
    candidate rendered again after a flip likewise); returning it as given is the same as no callback, bit for
    bit."""
    shapes = []

    def identity(p, i, t, kwargs):
        shapes.append(tuple(kwargs["latents"].shape))
        kwargs["latents"] = kwargs["latents"].clone()
        return kwargs

    plain = kind.images(pipe(**kind.inputs(output_type="latent")))
    called = kind.images(pipe(**kind.inputs(output_type="latent"), callback_on_step_end=identity))
    assert torch.equal(plain, called)
    population = at_steps(CDGSConfig(), kind.inputs()["num_inference_steps"]).population  # the call's own
    assert all(shape[1:] == plain.shape[1:] for shape in shapes)
    first_pass = next(j for j, shape in enumerate(shapes) if shape[0] != population)
    assert first_pass > 0 and all(shape[0] == population for shape in shapes[:first_pass])
    assert {shape[0] for shape in shapes[first_pass:]} == {plain.shape[0]}  # one prompt, one output per render


class _GuidanceSpy(PipelineCallback):
    """Records, at every call, the step, the pipeline's guidance scale and the rows of ``prompt_embeds``."""

    tensor_inputs = ["prompt_embeds"]

    def __init__(self):
        super().__init__(cutoff_step_ratio=1.0)
        self.seen = []

    def callback_fn(self, pipeline, step_index, timestep, callback_kwargs):
        self.seen.append((step_index, float(pipeline._guidance_scale), callback_kwargs["prompt_embeds"].shape[0]))
        return callback_kwargs


def _parent(kind, tmp_path):
    parent = kind.parent(**kind.components(tmp_path), **kind.extra)
    parent.set_progress_bar_config(disable=True)
    return parent


@pytest.mark.parametrize("ratio", [0.25, 0.5])
@pytest.mark.parametrize("name", PANORAMA)
def test_builtin_cfg_cutoff_callbacks_do_on_every_window_what_they_do_on_the_parent(name, tmp_path, ratio):
    """diffusers' ``SDCFGCutoffCallback`` / ``SDXLCFGCutoffCallback``: on the parent, guidance is off from step
    ``int(T * ratio)`` on. Under the default search every window's schedule and the pass see the parent's guidance
    scale and ``prompt_embeds`` at every step, and the model is asked without the unconditional branch there.
    (diffusers has no CogVideoX cutoff callback: CogVideoXPipeline fixes CFG at the call's start.)"""
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    cutoff = SDXLCFGCutoffCallback if kind.name == "sdxl" else SDCFGCutoffCallback
    steps = 4
    parent_spy, spy = _GuidanceSpy(), _GuidanceSpy()
    parent = _parent(kind, tmp_path)
    parent(
        **{k: v for k, v in kind.inputs(num_inference_steps=steps, guidance_scale=5.0).items()},
        callback_on_step_end=MultiPipelineCallbacks([cutoff(cutoff_step_ratio=ratio), parent_spy]),
    )
    on_parent = {i: (g, rows) for i, g, rows in parent_spy.seen}
    assert sorted(on_parent) == list(range(steps))
    assert on_parent[steps - 1][0] == 0.0 and on_parent[0][0] == 5.0  # the cutoff did happen on the parent

    batches = []
    hook = pipe.unet.register_forward_pre_hook(lambda m, args: batches.append(args[0].shape[0]))
    try:
        pipe(**kind.inputs(num_inference_steps=steps, guidance_scale=5.0))
        plain_rows = sum(batches)
        batches.clear()
        out = pipe(
            **kind.inputs(num_inference_steps=steps, guidance_scale=5.0),
            callback_on_step_end=MultiPipelineCallbacks([cutoff(cutoff_step_ratio=ratio), spy]),
        )
        cut_rows = sum(batches)
    finally:
        hook.remove()
    assert kind.images(out) is not None
    assert len(spy.seen) > steps  # every window's steps and the pass
    assert all((g, rows) == on_parent[i] for i, g, rows in spy.seen)
    assert cut_rows < plain_rows  # the unconditional branch is not asked after the cutoff


def test_callback_cfg_changes_the_guidance(kind, pipe):
    """A callback that raises the guidance scale mid-run changes the result (the predictor reads it every call).
    Qwen-Image's CFG weight is ``true_cfg_scale``, fixed for the call on its parent, and its ``guidance_scale`` is for
    a guidance embedding the model lacks: there, as on the parent, the callback changes nothing."""

    def raise_guidance(p, i, t, kwargs):
        p._guidance_scale = 12.0
        return kwargs

    plain = pipe(**kind.inputs(output_type="latent", method="multidiffusion", num_candidates=1, guidance_scale=3.0))
    changed = pipe(
        **kind.inputs(output_type="latent", method="multidiffusion", num_candidates=1, guidance_scale=3.0),
        callback_on_step_end=raise_guidance,
    )
    if kind.name == "qwenimage":
        assert _max_diff(kind.images(plain), kind.images(changed)) == 0
        return
    assert _max_diff(kind.images(plain), kind.images(changed)) > 1e-5


def test_cfg_runs_both_branches(kind, pipe):
    """guidance_scale (Qwen-Image: true_cfg_scale) > 1 runs the unconditional branch (the output changes with the
    scale); 1 does not."""
    one = pipe(**kind.inputs(output_type="latent", **{kind.cfg: 1.0}))
    six = pipe(**kind.inputs(output_type="latent", **{kind.cfg: 6.0}))
    assert _max_diff(kind.images(one), kind.images(six)) > 1e-5


def test_progress_bar_reaches_its_total(kind, pipe):
    """The pipeline's own tqdm bar: configured with ``set_progress_bar_config`` and run to its total."""
    stderr = io.StringIO()
    pipe.set_progress_bar_config(file=stderr, disable=False, ncols=120)
    pipe(**kind.inputs(num_inference_steps=3, method="multidiffusion", num_candidates=1))
    text = stderr.getvalue()
    assert "CDGS multidiffusion" in text
    assert "3/3" in text
    pipe.set_progress_bar_config(disable=True)
    stderr2 = io.StringIO()
    pipe.set_progress_bar_config(file=stderr2, disable=True)
    pipe(**kind.inputs(num_inference_steps=3))
    assert stderr2.getvalue() == ""


def test_to_dtype_and_device(kind, pipe):
    """``pipe.to`` moves every model component (as DiffusionPipeline.to does for the parents)."""
    models = [c for c in pipe.components.values() if isinstance(c, torch.nn.Module)]
    assert all(m.dtype == torch.float32 for m in models)
    pipe.to(torch.float16)
    assert all(m.dtype == torch.float16 for m in models)
    pipe.to("cpu")
    assert all(m.device.type == "cpu" for m in models)


def test_interrupt_stops_at_the_step_it_is_set(kind, pipe):
    steps = []

    def stop_after_first(p, i, t, kwargs):
        steps.append(i)
        p._interrupt = True
        return kwargs

    pipe(
        **kind.inputs(num_inference_steps=4, method="multidiffusion", num_candidates=1),
        callback_on_step_end=stop_after_first,
    )
    assert steps == [0]


@pytest.mark.parametrize("name", PANORAMA)  # CogVideoX's transformer has no sliceable attention (nor its parent)
def test_attention_slicing_and_sdpa_give_the_same_output(name, tmp_path):
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    expected = kind.images(pipe(**kind.inputs()))
    pipe.enable_attention_slicing(slice_size=1)
    sliced = kind.images(pipe(**kind.inputs()))
    pipe.disable_attention_slicing()
    assert _max_diff(sliced, expected) < 1e-3


# -- PipelineLatentTesterMixin ----------------------------------------------------------------------------------------


def test_output_types_are_one_result(kind, pipe):
    """``pt``, ``np`` and ``pil`` are the same images; ``latent`` decodes to them."""
    np_out = _as_array(kind.images(pipe(**kind.inputs(output_type="np"))))
    pt_out = kind.images(pipe(**kind.inputs(output_type="pt")))
    pil_out = kind.images(pipe(**kind.inputs(output_type="pil")))
    if kind.output == "frames":
        pt_np = _as_array(pt_out.permute(0, 1, 3, 4, 2))
        pil_np = np.stack([np.stack([np.asarray(f) for f in video]) for video in pil_out]) / 255.0
    else:
        pt_np = _as_array(pt_out.permute(0, 2, 3, 1))
        pil_np = np.stack([np.asarray(im) for im in pil_out]) / 255.0
    assert _max_diff(pt_np, np_out) < 1e-5
    assert _max_diff(pil_np, np_out) <= 1 / 255 + 1e-6
    latents = kind.images(pipe(**kind.inputs(output_type="latent")))
    assert latents.shape[0] == np_out.shape[0]
    if kind.name == "sd":  # the decode of the returned latent is the returned image
        with torch.no_grad():
            image = pipe.vae.decode(latents / pipe.vae.config.scaling_factor, return_dict=False)[0]
        image = pipe.image_processor.postprocess(image, output_type="np")
        assert _max_diff(image, np_out) < 1e-4


def test_latents_argument_is_the_starting_noise(kind, pipe):
    """Passing the noise a generator would draw gives the generator's result (PipelineLatentTesterMixin)."""
    seeded = kind.images(pipe(**kind.inputs(output_type="latent", method="multidiffusion", num_candidates=1)))
    g = torch.Generator().manual_seed(0)
    if kind.name == "video":
        shape = (1, 5, pipe.transformer.config.in_channels, 8, 8)
        noise = torch.randn(shape, generator=g) * pipe.scheduler.init_noise_sigma
    elif kind.name == "wan":  # Wan draws (B, C, F, h, w); the long-video latents are (B, F, C, h, w)
        noise = torch.randn((1, pipe.transformer.config.in_channels, 5, 2, 2), generator=g).permute(0, 2, 1, 3, 4)
    elif kind.name == "hunyuan15":  # HunyuanVideo 1.5 draws (B, C, F, h, w) too: 9 latent frames of 4 x 4
        noise = torch.randn((1, pipe.vae.config.latent_channels, 9, 4, 4), generator=g).permute(0, 2, 1, 3, 4)
    elif kind.name == "ltx":  # LTX draws (B, C, F, h, w) (then packs it)
        noise = torch.randn((1, pipe.transformer.config.in_channels, 4, 8, 8), generator=g).permute(0, 2, 1, 3, 4)
    elif kind.name in ("flux2klein", "flux2"):  # FLUX.2 draws its noise patchified, (B, 4 C, h / 2, w / 2)
        f = 2 * pipe.vae_scale_factor
        shape = (1, pipe.transformer.config.in_channels, kind._inputs["height"] // f, kind._inputs["width"] // f)
        noise = pipe._unpatchify_latents(torch.randn(shape, generator=g))
    else:
        f = pipe.vae_scale_factor
        h, w = kind._inputs["height"] // f, kind._inputs["width"] // f
        # FlowMatchEuler has no init_noise_sigma: its pipelines draw unscaled noise (the flow starts at s = 1)
        noise = torch.randn((1, 4, h, w), generator=g) * getattr(pipe.scheduler, "init_noise_sigma", 1.0)
    given = kind.images(
        pipe(**kind.inputs(output_type="latent", method="multidiffusion", num_candidates=1), latents=noise)
    )
    assert _max_diff(given, seeded) < 1e-5


# -- PipelineFromPipeTesterMixin --------------------------------------------------------------------------------------


def test_from_pipe_shares_components_both_ways(kind, tmp_path):
    """``Ours.from_pipe(parent)`` shares the parent's modules and gives what ours built directly gives; and the parent
    built back from ours is the parent (same output as the original parent)."""
    comps = kind.components(tmp_path)
    parent = kind.parent(**comps, **kind.extra)
    parent.set_progress_bar_config(disable=True)
    ours = kind.cls.from_pipe(parent)
    ours.set_progress_bar_config(disable=True)
    assert type(ours) is kind.cls
    for name, module in parent.components.items():
        if isinstance(module, torch.nn.Module):
            assert ours.components[name] is module, name
    direct = kind.pipe(tmp_path, comps)
    assert _max_diff(kind.images(ours(**kind.inputs())), kind.images(direct(**kind.inputs()))) == 0
    back = kind.parent.from_pipe(ours)
    assert type(back) is kind.parent
    call = {k: v for k, v in kind.inputs(output_type="latent").items() if k not in ("window_size", "window_frames")}
    if kind.output == "frames":
        call["num_frames"] = 9
    else:
        call["width"] = call["height"]
    before = parent(**call)
    after = back(**{**call, "generator": torch.Generator().manual_seed(0)})
    key = kind.output
    assert _max_diff(getattr(after, key), getattr(before, key)) == 0


# -- SDFunctionTesterMixin (the panorama pipelines) -------------------------------------------------------------------


@pytest.mark.parametrize("name", PANORAMA)
def test_vae_slicing_and_tiling_keep_the_output(name, tmp_path):
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    inputs = kind.inputs(prompt=["a canyon", "a forest"], decode_mode="full")
    expected = kind.images(pipe(**inputs))
    pipe.vae.enable_slicing()
    sliced = kind.images(pipe(**kind.inputs(prompt=["a canyon", "a forest"], decode_mode="full")))
    pipe.vae.disable_slicing()
    assert _max_diff(sliced, expected) < 1e-3
    assert not pipe.vae.use_tiling
    tiled = kind.images(pipe(**kind.inputs(prompt=["a canyon", "a forest"], decode_mode="tiled")))
    assert not pipe.vae.use_tiling  # restored after the tiled decode
    assert np.isfinite(_as_array(tiled)).all()


@pytest.mark.parametrize("name", PANORAMA)
def test_freeu_changes_the_output_and_disabling_restores_it(name, tmp_path):
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    plain = kind.images(pipe(**kind.inputs(output_type="latent")))
    pipe.enable_freeu(s1=0.9, s2=0.2, b1=1.2, b2=1.4)
    freeu = kind.images(pipe(**kind.inputs(output_type="latent")))
    pipe.disable_freeu()
    restored = kind.images(pipe(**kind.inputs(output_type="latent")))
    assert _max_diff(freeu, plain) > 1e-4
    assert _max_diff(restored, plain) == 0


@pytest.mark.parametrize("name", PANORAMA)
def test_fused_qkv_projections_keep_the_output(name, tmp_path):
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    plain = kind.images(pipe(**kind.inputs(output_type="latent")))
    pipe.fuse_qkv_projections()
    fused = kind.images(pipe(**kind.inputs(output_type="latent")))
    pipe.unfuse_qkv_projections()
    restored = kind.images(pipe(**kind.inputs(output_type="latent")))
    assert _max_diff(fused, plain) < 1e-3
    assert _max_diff(restored, plain) < 1e-5


@pytest.mark.parametrize("value", [0, 2.5, "2"])
def test_bad_outputs_per_prompt_are_refused_naming_the_argument(kind, pipe, value):
    with pytest.raises(ValueError, match=kind.per_prompt):
        pipe(**kind.inputs(), **{kind.per_prompt: value})


def test_more_outputs_than_candidates_is_refused_and_the_default_population_grows(kind, pipe):
    with pytest.raises(ValueError, match=f"{kind.per_prompt}.* 3 must be at most `num_candidates` 2"):
        pipe(**kind.inputs(), num_candidates=2, **{kind.per_prompt: 3})
    # no num_candidates: cdgs's default population (4) grows to hold the 5 requested outputs
    out = pipe(**kind.inputs(num_inference_steps=3, output_type="latent"), **{kind.per_prompt: 5})
    assert len(kind.images(out)) == 5
