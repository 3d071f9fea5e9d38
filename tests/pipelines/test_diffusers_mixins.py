"""What diffusers' own pipeline tests pin down beyond the mixins' outputs, asserted on every CDGS pipeline under the
default method: the parent's argument names, its cache hooks' state per step (pyramid attention broadcast and
FasterCache, as ``PyramidAttentionBroadcastTesterMixin`` / ``FasterCacheTesterMixin`` check it), ``current_timestep``,
the parent's size rounding and short-video defaults, the order of the input errors (the parent's first) and few-step
schedules.

diffusers' test files themselves need the hub's tiny tokenizers (``hf-internal-testing/...``); with local stand-ins
they were run on every CDGS class (the note of issue 36 has the command and the table), and each failure they showed
is one of the checks here."""

import inspect
import logging

import pytest
import torch
from diffusers import FasterCacheConfig, PyramidAttentionBroadcastConfig
from pipeline_kinds import KINDS, kind_params

# The parent's __call__ parameters a CDGS pipeline does not take, and why (anything else missing is a failure).
NOT_OFFERED = {
    "sd": {"kwargs", "sigmas", "timesteps"},  # custom schedules: the search builds its schedule from the scheduler
    "sdxl": {  # the same, and SDXL's refiner hand-off and negative micro-conditioning (one window size per call)
        "kwargs",
        "sigmas",
        "timesteps",
        "denoising_end",
        "negative_crops_coords_top_left",
        "negative_original_size",
        "negative_target_size",
    },
    "video": {"timesteps"},
    "flux": {"sigmas"},
    "wan": set(),
    "ltx": {"timesteps"},
    # custom schedules, and skip-layer guidance (its extra model calls per step are not windowed yet)
    "sd3": {
        "mu",
        "sigmas",
        "skip_guidance_layers",
        "skip_layer_guidance_scale",
        "skip_layer_guidance_start",
        "skip_layer_guidance_stop",
    },  # fmt: skip
    "zimage": {"sigmas"},
    "qwenimage": {"sigmas"},
    "flux2klein": {"sigmas"},
    "flux2": {"sigmas"},
    "hunyuan15": {"sigmas"},
}
# the families whose parent keeps `current_timestep` and supports diffusers' cache hooks on its transformer
TIMESTEPPED = ("video", "flux", "wan", "ltx", "qwenimage", "flux2klein", "flux2")
CACHED = ("video", "flux")  # the families diffusers runs the PAB / FasterCache mixins on


def _callback_latents(pipe, call) -> list:
    """Every ``latents`` the step-end callback sees in one call (seed 0)."""
    seen = []

    def record(p, i, t, tensors):
        seen.append(tensors["latents"].clone())
        return tensors

    pipe(**{**call, "generator": torch.Generator().manual_seed(0)}, callback_on_step_end=record)
    return seen


def _interrupted_at(pipe, call, stop_at: int):
    """The call (seed 0) with ``pipe._interrupt`` set at the ``stop_at``-th callback; (output, callbacks made)."""
    calls = []

    def interrupt(p, i, t, tensors):
        calls.append(i)
        if len(calls) == stop_at:
            p._interrupt = True
        return tensors

    out = pipe(**{**call, "generator": torch.Generator().manual_seed(0)}, callback_on_step_end=interrupt)
    return out, len(calls)


@pytest.fixture(params=kind_params())
def kind(request):
    return KINDS[request.param]


def _native(kind, pipe, **overrides) -> dict:
    """The kind's small call at the pipeline's native size (one window), with no window argument."""
    kwargs = kind.inputs(output_type="pt", **overrides)
    kwargs.pop("window_size", None)
    kwargs.pop("window_frames", None)
    if kind.output == "images":
        side = pipe._default_window() * pipe.vae_scale_factor
        kwargs.setdefault("height", side)
        kwargs.update(height=overrides.get("height", side), width=overrides.get("width", side))
    else:
        native = (pipe.native_latent_frames() - 1) * pipe.vae_scale_factor_temporal + 1
        kwargs["num_frames"] = overrides.get("num_frames", native)
    return kwargs


def test_every_parent_argument_is_taken_but_the_documented_few(kind):
    parent = set(inspect.signature(kind.parent.__call__).parameters)
    ours = set(inspect.signature(kind.cls.__call__).parameters)
    assert parent - ours == NOT_OFFERED[kind.name]


@pytest.mark.parametrize("name", TIMESTEPPED)
def test_current_timestep_is_the_steps_level_during_it_and_none_after(name, tmp_path):
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    seen = []

    def check(p, i, t, kwargs):
        seen.append((float(p.current_timestep), float(t)))
        return {}

    pipe(**_native(kind, pipe, num_inference_steps=3), callback_on_step_end=check)
    assert len(seen) == 3 and all(abs(a - b) < 1e-3 for a, b in seen), seen
    assert pipe.current_timestep is None


def _hooks(denoiser, name):
    for module in denoiser.modules():
        registry = getattr(module, "_diffusers_hook", None)
        hook = registry.get_hook(name) if registry is not None else None
        if hook is not None:
            yield hook


@pytest.mark.parametrize("name", CACHED)
def test_pyramid_attention_broadcast_counts_the_parents_steps_and_resets(name, tmp_path):
    """As ``PyramidAttentionBroadcastTesterMixin``: at step i every hook has run i + 1 times and holds a cache; after
    the call every state is reset. (Extra model calls inside a step would run the counter ahead.)"""
    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    config = PyramidAttentionBroadcastConfig(
        spatial_attention_block_skip_range=2,
        spatial_attention_timestep_skip_range=(100, 800),
        spatial_attention_block_identifiers=["transformer_blocks"],
        current_timestep_callback=lambda: pipe.current_timestep,
    )
    pipe.transformer.enable_cache(config)
    hooks = list(_hooks(pipe.transformer, "pyramid_attention_broadcast"))
    assert hooks and all(h.state.cache is None for h in hooks)
    steps = []

    def check(p, i, t, kwargs):
        steps.append([(h.state.iteration, h.state.cache is not None) for h in hooks])
        return {}

    pipe(**_native(kind, pipe, num_inference_steps=3), callback_on_step_end=check)
    assert steps == [[(i + 1, True)] * len(hooks) for i in range(3)]
    assert all(h.state.iteration == 0 and h.state.cache is None for h in hooks)


@pytest.mark.parametrize("name", CACHED)
def test_faster_cache_counts_the_parents_steps_and_resets(name, tmp_path):
    """As ``FasterCacheTesterMixin.test_faster_cache_state``: the denoiser's and every block's iteration is i + 1 at
    step i, their caches set; all reset after the call."""
    from diffusers.hooks.faster_cache import _FASTER_CACHE_BLOCK_HOOK, _FASTER_CACHE_DENOISER_HOOK

    kind = KINDS[name]
    pipe = kind.pipe(tmp_path)
    config = FasterCacheConfig(
        spatial_attention_block_skip_range=2,
        spatial_attention_timestep_skip_range=(-1, 901),
        unconditional_batch_skip_range=2,
        attention_weight_callback=lambda _: 0.5,
        current_timestep_callback=lambda: pipe.current_timestep,
        is_guidance_distilled=name == "flux",  # FLUX.1's guidance is an embedding: no unconditional branch
    )
    pipe.transformer.enable_cache(config)
    denoiser = next(_hooks(pipe.transformer, _FASTER_CACHE_DENOISER_HOOK))
    blocks = list(_hooks(pipe.transformer, _FASTER_CACHE_BLOCK_HOOK))
    assert blocks
    steps = []

    def check(p, i, t, kwargs):
        steps.append((denoiser.state.iteration, [(b.state.iteration, b.state.cache is not None) for b in blocks]))
        return {}

    pipe(**_native(kind, pipe, num_inference_steps=4), callback_on_step_end=check)
    assert steps == [(i + 1, [(i + 1, True)] * len(blocks)) for i in range(4)]
    assert denoiser.state.iteration == 0 and all(b.state.iteration == 0 and b.state.cache is None for b in blocks)


def test_flux_rounds_a_size_off_its_grid_down_as_the_parent_with_the_parents_warning(tmp_path, caplog):
    kind = KINDS["flux"]
    components = kind.components(tmp_path)
    parent = kind.parent(**components)
    parent.set_progress_bar_config(disable=True)
    ours = kind.pipe(tmp_path, components)
    grid = ours.vae_scale_factor * 2
    call = dict(kind.inputs(output_type="pt"), height=2 * grid + 7, width=4 * grid + 3)
    call.pop("window_size")
    expected = parent(**{**call, "generator": torch.Generator().manual_seed(0)}).images
    with caplog.at_level(logging.WARNING):
        got = ours(**{**call, "generator": torch.Generator().manual_seed(0)}).images
    assert got.shape == expected.shape and got.shape[-2:] == (2 * grid, 4 * grid)
    assert torch.allclose(got, expected, atol=1e-4)
    assert (
        f"`height` and `width` have to be divisible by {grid} but are {2 * grid + 7} and {4 * grid + 3}" in caplog.text
    )


@pytest.mark.parametrize("off_grid", [0, 2], ids=["4k+1", "off-grid"])
@pytest.mark.parametrize("name", ["video", "wan", "ltx"])
def test_a_video_shorter_than_the_native_clip_is_one_window_as_the_parent_makes_it(name, off_grid, tmp_path):
    """diffusers' own Wan test asks for 9 frames with no window argument: the default window is the native clip
    shortened to the video, and the call is the parent's -- also for a num_frames off the 4k+1 grid, which the
    parents floor to it (as the CDGS call does, with a warning) rather than refuse."""
    kind = KINDS[name]
    components = kind.components(tmp_path)
    parent = kind.parent(**components)
    parent.set_progress_bar_config(disable=True)
    ours = kind.pipe(tmp_path, components)
    frames = ours.vae_scale_factor_temporal + 1 + off_grid  # two latent frames, shorter than every native clip
    call = _native(kind, ours, num_frames=frames)
    expected = parent(**{**call, "generator": torch.Generator().manual_seed(0)}).frames
    got = ours(**{**call, "generator": torch.Generator().manual_seed(0)}).frames
    assert got.shape == expected.shape
    assert torch.allclose(got.float(), expected.float(), atol=1e-4)


def test_the_parents_input_errors_come_before_the_searchs(kind, tmp_path):
    """A prompt and prompt embeds together is the parent's error (Z-Image's parent takes both, the embeds winning: its
    error is a height off its 16-px grid); a knob out of range beside it is the search's: the parent's is the one
    raised."""
    pipe = kind.pipe(tmp_path)
    if kind.name == "zimage":
        call, error = kind.inputs(height=40, elite_fraction=5.0), "Height must be divisible by 16"
    else:
        call, error = kind.inputs(prompt_embeds=torch.zeros(1, 4, 32), elite_fraction=5.0), "Cannot forward both"
    with pytest.raises(ValueError, match=error):
        pipe(**call)


def test_flux_true_cfg_embeds_of_different_shapes_are_the_parents_error_first(tmp_path):
    pipe = KINDS["flux"].pipe(tmp_path)
    call = KINDS["flux"].inputs(prompt=None, elite_fraction=5.0, true_cfg_scale=2.0)
    call.update(
        prompt_embeds=torch.randn(1, 4, 32),
        pooled_prompt_embeds=torch.randn(1, 32),
        negative_prompt_embeds=torch.randn(1, 5, 32),
        negative_pooled_prompt_embeds=torch.randn(1, 32),
    )
    with pytest.raises(ValueError, match="must have the same shape when passed directly"):
        pipe(**call)


@pytest.mark.parametrize("steps", [1, 2])
def test_a_few_step_call_runs_under_the_default_and_says_what_the_search_did(steps, tmp_path, caplog):
    """FLUX.1 schnell's 1-4 steps: with fewer than two inversion levels the default runs one candidate per output on
    every window, nothing pruned or ranked, in one logged line (a population asked for is still refused)."""
    kind = KINDS["flux"]
    pipe = kind.pipe(tmp_path)
    call = kind.inputs(num_inference_steps=steps, output_type="latent")
    with caplog.at_level(logging.WARNING, logger="cdgs_gen.pipelines.call"):
        out = pipe(**call)
    lines = [r.getMessage() for r in caplog.records if r.name == "cdgs_gen.pipelines.call"]
    assert len(lines) == 1 and lines[0].startswith(f"CDGS: {steps} steps are too few for the curvature score")
    assert "one candidate per output, nothing pruned or ranked" in lines[0]
    assert out.window_evaluations.get("prune", 0) == 0 and out.window_evaluations.get("final", 0) == 0
    assert out.scores is None and torch.isfinite(out.images).all()
    with pytest.raises(ValueError, match="curvature score needs 2 inversion levels"):
        pipe(**kind.inputs(num_inference_steps=steps, output_type="latent", num_candidates=4))


def test_an_interrupt_returns_the_latents_the_step_callback_last_saw(kind, tmp_path):
    """diffusers' ``test_pipeline_interrupt`` on several windows under the default: ``pipe._interrupt`` set by the
    step-end callback at a step stops the call there, and the output (``output_type="latent"``) is the latents that
    callback saw -- the canvas as it stands mid-sequence (each prompt's first candidate; nothing is ranked)."""
    pipe = kind.pipe(tmp_path)
    call = kind.inputs(output_type="latent", num_inference_steps=4)
    seen = _callback_latents(pipe, call)
    stop_at = len(seen) // 2 + 1  # a step in the middle of the call: mid-sequence (or in the pass)
    out, made = _interrupted_at(pipe, call, stop_at)
    assert made == stop_at  # no step after the interrupt
    got = kind.images(out)
    population = seen[stop_at - 1]
    b = population.shape[0] // got.shape[0]
    assert b > 1  # the default's population: the output is each prompt's first candidate, unranked
    expected = kind.returned(pipe, population[::b])
    if kind.output == "frames" and expected.shape != got.shape:  # CogVideoX-style (B, F, C, H, W) against the canvas
        expected = expected.permute(0, 2, 1, 3, 4)
    assert got.shape == expected.shape
    assert torch.allclose(got, expected, atol=1e-5)
    assert out.scores is None


def test_a_vae_without_tiled_decoding_decodes_a_wide_panorama_whole(tmp_path):
    """diffusers' ``test_multi_vae`` swaps in VAEs without tiled decoding (AsymmetricAutoencoderKL, the consistency
    decoder): ``decode_mode="auto"`` decodes a wide panorama whole with them, as the parent decodes its image, and an
    explicit ``"tiled"`` is refused in one line."""
    from diffusers import AsymmetricAutoencoderKL

    kind = KINDS["sd"]  # SDXL decodes through the same body
    components = kind.components(tmp_path)
    blocks = [8, 8, 8, 8]
    components["vae"] = AsymmetricAutoencoderKL(
        down_block_types=["DownEncoderBlock2D"] * 4, down_block_out_channels=blocks, layers_per_down_block=1,
        up_block_types=["UpDecoderBlock2D"] * 4, up_block_out_channels=blocks, layers_per_up_block=1,
        latent_channels=4, norm_num_groups=4, sample_size=32,
    ).eval()  # fmt: skip
    assert not hasattr(components["vae"], "use_tiling")
    pipe = kind.pipe(tmp_path, components)
    call = kind.inputs(output_type="pt", num_inference_steps=2)
    window_px = pipe._default_window() * pipe.vae_scale_factor
    call["width"] = 4 * window_px  # wider than two windows: "auto" would tile
    call.pop("window_size", None)
    images = pipe(**call).images
    assert images.shape[-2:] == (call["height"], call["width"])
    assert torch.isfinite(images).all()
    with pytest.raises(
        ValueError, match="`decode_mode` 'tiled' needs a VAE with tiled decoding; AsymmetricAutoencoder"
    ):
        pipe.validate_call(**{**call, "decode_mode": "tiled"})


@pytest.mark.parametrize("where", ["sequence", "pass"])
def test_an_interrupt_in_the_short_searchs_pass_returns_what_the_callback_saw(where, tmp_path):
    """The short search renders only the winner in its pass: an interrupt there returns the rendered row at that
    step, and one mid-sequence the canvas of the population's first candidate."""
    from cdgs_gen import CDGSConfig

    kind = KINDS["sd"]
    pipe = kind.pipe(tmp_path)
    call = kind.inputs(output_type="latent", num_inference_steps=8, num_candidates=3)
    call["search"] = CDGSConfig.short_search(num_candidates=3)
    seen = _callback_latents(pipe, call)
    stop_at = 2 if where == "sequence" else len(seen) - 1
    assert (seen[stop_at - 1].shape[0] == 1) == (where == "pass")  # the pass renders one row, the sequence three
    got = kind.images(_interrupted_at(pipe, call, stop_at)[0])
    expected = seen[stop_at - 1][:: seen[stop_at - 1].shape[0] // got.shape[0]]
    assert torch.allclose(got, expected, atol=1e-5)
