import warnings

import numpy as np
import pytest
import torch
from diffusers import PNDMScheduler

from cdgs_gen import CDGSConfig
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
from cdgs_gen.testing.tiny_components import tiny_sd_components

# tiny UNet: sample_size 16 latent px windows; VAE factor 8; 64 x 384 px -> latent 8 x 48 -> 5 windows at stride 8


@pytest.fixture(scope="module")
def components(tmp_path_factory):
    return tiny_sd_components(tmp_path_factory.mktemp("tiny_sd"))


@pytest.fixture
def pipe(components):
    p = CDGSPanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


FAST = dict(height=64, width=384, num_inference_steps=4, output_type="latent")


def test_multidiffusion_matches_diffusers_panorama_pipeline_with_real_overlap(tmp_path):
    """Peer check: one candidate, stride 8, DDIM eta=0 equals StableDiffusionPanoramaPipeline on the same
    components and seed, for a panorama several windows wide (diffusers' views are hard-coded to 64 latent px)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from diffusers import StableDiffusionPanoramaPipeline
    comps = tiny_sd_components(tmp_path)
    comps["unet"].register_to_config(sample_size=64)
    comps.pop("image_encoder")
    reference = StableDiffusionPanoramaPipeline(**comps)
    reference.set_progress_bar_config(disable=True)
    comps.pop("requires_safety_checker")
    ours = CDGSPanoramaPipeline(**comps, image_encoder=None, requires_safety_checker=False)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(
        prompt="a mountain range",
        height=64,
        width=8 * (64 + 3 * 8),
        num_inference_steps=5,
        guidance_scale=6.0,
        output_type="latent",
    )  # latent 8 x 88: 4 overlapping views
    expected = reference(**kwargs, generator=_gen(3)).images
    got = ours(**kwargs, generator=_gen(3), method="multidiffusion", stride=8, num_candidates=1).images
    assert got.shape == expected.shape == (1, 4, 8, 88)
    assert torch.allclose(got, expected, atol=1e-5, rtol=1e-4), (got - expected).abs().max()


@pytest.mark.parametrize("method", ["multidiffusion", "resample", "cdgs"])
def test_every_method_returns_the_requested_count_best_first(pipe, method):
    resample = {} if method == "multidiffusion" else {"max_resample": 2}  # multidiffusion refuses it: no effect
    out = pipe(
        "a beach", **FAST, method=method, num_candidates=3, num_images_per_prompt=2, generator=_gen(), **resample
    )
    assert out.images.shape == (2, 4, 8, 48)
    assert out.scores.shape == (1, 2)
    assert (out.scores[:, 1:] >= out.scores[:, :-1]).all()
    assert out.window_evaluations["sample"] > 0


def test_cfg_pairs_each_prompt_with_its_own_candidates(pipe):
    """Two prompts x two candidates in one call equal each prompt run alone (diffusers' panorama pairs wrongly)."""
    gens = [_gen(s) for s in range(4)]
    both = pipe(
        ["a red sky", "a green field"],
        **FAST,
        method="multidiffusion",
        num_candidates=2,
        num_images_per_prompt=2,
        generator=gens,
    ).images
    for k, prompt in enumerate(["a red sky", "a green field"]):
        alone = pipe(
            prompt,
            **FAST,
            method="multidiffusion",
            num_candidates=2,
            num_images_per_prompt=2,
            generator=[_gen(2 * k), _gen(2 * k + 1)],
        ).images
        assert torch.allclose(both[2 * k : 2 * k + 2], alone, atol=1e-5)


def test_guidance_rescale_is_diffusers_formula_applied_by_hand(pipe):
    """One window (128 px wide), one candidate: the first step's latents are DDIM's step from the UNet's two branches
    combined by hand (eps = u + s (c - u), then rescaled to the text branch's std, Lin et al. eq. 15-16)."""
    scale, phi = 5.0, 0.7
    calls = []

    def record(module, args, kwargs, output):
        calls.append(
            (args[0] if args else kwargs["sample"], output[0] if isinstance(output, tuple) else output.sample)
        )

    seen = {}

    def first_step(p, i, t, kwargs):
        seen.setdefault(i, kwargs["latents"].clone())
        return kwargs

    handle = pipe.unet.register_forward_hook(record, with_kwargs=True)
    try:
        pipe(
            "a city",
            height=64,
            width=128,
            num_inference_steps=4,
            output_type="latent",
            method="multidiffusion",
            num_candidates=1,
            guidance_scale=scale,
            guidance_rescale=phi,
            generator=_gen(),
            callback_on_step_end=first_step,
        )
    finally:
        handle.remove()
    sample, out = calls[0]
    u, c = out.float().chunk(2)
    guided = u + scale * (c - u)
    dims = tuple(range(1, guided.ndim))
    rescaled = guided * c.std(dim=dims, keepdim=True) / guided.std(dim=dims, keepdim=True)
    eps = phi * rescaled + (1 - phi) * guided
    assert (eps - guided).abs().max() > 1e-3  # the rescale is visible here: the check below can tell them apart
    scheduler = type(pipe.scheduler).from_config(pipe.scheduler.config)
    scheduler.set_timesteps(4)
    expected = scheduler.step(eps, scheduler.timesteps[0], sample.chunk(2)[0]).prev_sample
    assert torch.allclose(seen[0], expected, atol=1e-5)
    unrescaled = scheduler.step(guided, scheduler.timesteps[0], sample.chunk(2)[0]).prev_sample
    assert not torch.allclose(seen[0], unrescaled, atol=1e-4)


def test_callback_can_change_latents_and_guidance(pipe):
    seen = []

    def callback(p, i, t, kwargs):
        seen.append(i)
        if i == 1:
            p._guidance_scale = 1.0
        return {"latents": kwargs["latents"] * 0.0} if i == 3 else {}

    out = pipe(
        "a lake", **FAST, method="multidiffusion", num_candidates=1, generator=_gen(), callback_on_step_end=callback
    )
    assert seen == [0, 1, 2, 3]
    assert torch.count_nonzero(out.images) == 0
    assert pipe.guidance_scale == 1.0


def test_circular_padding_wraps_windows_over_the_seam(pipe):
    flat = pipe("a desert", **FAST, method="multidiffusion", num_candidates=1, generator=_gen()).images
    wrap = pipe(
        "a desert", **FAST, method="multidiffusion", num_candidates=1, circular_padding=True, generator=_gen()
    ).images
    assert wrap.shape == flat.shape
    assert not torch.allclose(wrap, flat)
    image = pipe(
        "a desert",
        height=64,
        width=384,
        num_inference_steps=2,
        method="multidiffusion",
        num_candidates=1,
        circular_padding=True,
        output_type="np",
        generator=_gen(),
    ).images
    assert image.shape == (1, 64, 384, 3) and np.isfinite(image).all()


def test_same_generator_same_panorama(pipe):
    a = pipe("a forest", **FAST, method="cdgs", num_candidates=3, max_resample=2, generator=_gen(5)).images
    b = pipe("a forest", **FAST, method="cdgs", num_candidates=3, max_resample=2, generator=_gen(5)).images
    assert torch.equal(a, b)


def test_windows_are_batched_under_the_budget(pipe):
    calls = []
    original = pipe.unet.forward

    def counting(*args, **kwargs):
        calls.append(args[0].shape[0])
        return original(*args, **kwargs)

    pipe.unet.forward = counting
    try:
        pipe(
            "a road",
            **FAST,
            method="multidiffusion",
            num_candidates=2,
            num_images_per_prompt=2,
            max_batch_windows=4,
            generator=_gen(),
        )
    finally:
        pipe.unet.forward = original
    # 2 candidates x 5 windows = 10 windows per step in calls of <= 4 windows (8 rows with CFG)
    assert calls == [8, 8, 4] * 4


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(height=60), "divisible"),
        (dict(width=100), "divisible"),
        (dict(width=64, window_size=16), "wider than the panorama"),  # asked for (a default window shrinks)
        (dict(stride=0), "stride"),
        (dict(stride=40), "stride"),
        (dict(method="syncdiffusio"), "method"),
        (dict(num_candidates=2, num_images_per_prompt=3), "num_images_per_prompt"),
        (dict(max_batch_windows=0), "max_batch_windows"),
        (dict(max_resample=-1), "max_resample"),
        (dict(elite_fraction=-0.1), "elite_fraction"),
        (dict(guidance_rescale=-1.0), "guidance_rescale"),
    ],
)
def test_bad_inputs_raise_clear_errors(pipe, kwargs, match):
    args = {**FAST, **kwargs}
    with pytest.raises(ValueError, match=match):
        pipe("a sea", **args)


def test_a_shipped_pndm_scheduler_is_replaced_by_ddim_from_its_config(components, caplog):
    """SD 1.x / 2.x checkpoints ship PNDM (here SD 1.5's scheduler_config.json): the call converts it to DDIM with
    the same schedule, says so once, and gives what a DDIM built by hand from that config gives."""
    import json
    from pathlib import Path

    from diffusers import DDIMScheduler

    shipped = json.loads((Path(__file__).parents[1] / "fixtures" / "sd15_scheduler_config.json").read_text())
    comps = dict(components)
    comps["scheduler"] = PNDMScheduler.from_config(shipped)
    pipe = CDGSPanoramaPipeline(**comps)
    pipe.set_progress_bar_config(disable=True)
    with caplog.at_level("WARNING"):
        got = pipe("a sea", **FAST, method="multidiffusion", num_candidates=1, generator=_gen()).images
    assert isinstance(pipe.scheduler, DDIMScheduler)
    assert sum("PNDMScheduler is not supported" in r.getMessage() for r in caplog.records) == 1
    cfg = pipe.scheduler.config
    assert (cfg.beta_schedule, cfg.beta_start, cfg.beta_end, cfg.steps_offset) == ("scaled_linear", 0.00085, 0.012, 1)
    assert (cfg.set_alpha_to_one, cfg.clip_sample, cfg.prediction_type) == (False, False, "epsilon")
    assert torch.equal(pipe.scheduler.alphas_cumprod, PNDMScheduler.from_config(shipped).alphas_cumprod)
    by_hand = dict(components)
    by_hand["scheduler"] = DDIMScheduler.from_config(shipped, clip_sample=False)
    ref = CDGSPanoramaPipeline(**by_hand)
    ref.set_progress_bar_config(disable=True)
    want = ref("a sea", **FAST, method="multidiffusion", num_candidates=1, generator=_gen()).images
    assert torch.equal(got, want)
    with caplog.at_level("WARNING"):
        caplog.clear()
        pipe("a sea", **FAST, method="multidiffusion", num_candidates=1, generator=_gen())
    assert not any("not supported" in r.getMessage() for r in caplog.records)  # converted once, for good


def test_save_load_round_trip(pipe, tmp_path):
    pipe.save_pretrained(tmp_path / "saved")
    loaded = CDGSPanoramaPipeline.from_pretrained(tmp_path / "saved")
    loaded.set_progress_bar_config(disable=True)
    a = pipe("a valley", **FAST, method="multidiffusion", num_candidates=1, generator=_gen()).images
    b = loaded("a valley", **FAST, method="multidiffusion", num_candidates=1, generator=_gen()).images
    assert torch.allclose(a, b, atol=1e-6)


def test_pil_output(pipe):
    out = pipe(
        "a river",
        height=64,
        width=384,
        num_inference_steps=2,
        method="multidiffusion",
        num_candidates=1,
        generator=_gen(),
    )
    assert out.images[0].size == (384, 64)


def test_loads_as_a_diffusers_custom_pipeline(pipe, tmp_path):
    from pathlib import Path

    from diffusers import DiffusionPipeline

    pipe.save_pretrained(tmp_path / "saved")
    file = Path(__file__).resolve().parents[2] / "pipelines" / "pipeline_cdgs_panorama.py"
    loaded = DiffusionPipeline.from_pretrained(tmp_path / "saved", custom_pipeline=str(file), trust_remote_code=True)
    assert type(loaded).__name__ == "CDGSPanoramaPipeline"
    loaded.set_progress_bar_config(disable=True)
    out = loaded("a hill", **FAST, method="multidiffusion", num_candidates=1, generator=_gen())
    assert out.images.shape == (1, 4, 8, 48)


def test_width_prompts_change_only_their_region(pipe):
    """Two placed prompts; changing the right one leaves the left columns bit-identical after two DDIM steps.

    Latent 8 x 96, windows 16 wide at stride 8, prompt centres at columns 24 and 72. Windows whose centre is at or
    left of 24 use only the left prompt; with two steps information travels two windows, so columns 0..15 (covered
    only by windows starting at 0 and 8) cannot see the right prompt."""
    kwargs = dict(
        height=64,
        width=768,
        num_inference_steps=2,
        output_type="latent",
        method="multidiffusion",
        num_candidates=1,
        prompt_layout="width",
    )
    a = pipe(["snowy peaks", "a calm lake"], generator=_gen(), **kwargs).images
    b = pipe(["snowy peaks", "a red desert"], generator=_gen(), **kwargs).images
    assert torch.equal(a[..., :16], b[..., :16])
    assert (a[..., 80:] - b[..., 80:]).abs().max() > 1e-3


def test_width_prompt_weights_interpolate_between_neighbours():
    from cdgs_gen.pipelines.conditioning import placed_prompt_weights

    w = placed_prompt_weights(torch.tensor([0, 16, 40, 80]), 16, 96, 2)  # centres 8, 24, 48, 88; prompts at 24, 72
    assert torch.allclose(w, torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.5, 0.5], [0.0, 1.0]], dtype=torch.float64))
    assert torch.allclose(w.sum(1), torch.ones(4, dtype=torch.float64))


def test_width_layout_needs_a_list_of_prompts(pipe):
    with pytest.raises(ValueError, match="prompt_layout"):
        pipe("one prompt", **FAST, prompt_layout="width")
    with pytest.raises(ValueError, match="prompt_layout"):
        pipe(["a"], **FAST, prompt_layout="diagonal")


@pytest.fixture(scope="module")
def random_lpips():
    import lpips

    return lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False)


def test_syncdiffusion_moves_the_latents_only_while_syncing(pipe, random_lpips):
    kwargs = dict(**FAST, num_candidates=1, generator=None)
    md = pipe("a canyon", **{**kwargs, "generator": _gen()}, method="multidiffusion").images
    off = pipe(
        "a canyon", **{**kwargs, "generator": _gen()}, method="syncdiffusion", sync_steps=0, sync_lpips=random_lpips
    )
    on = pipe(
        "a canyon", **{**kwargs, "generator": _gen()}, method="syncdiffusion", sync_steps=2, sync_lpips=random_lpips
    )
    assert torch.equal(off.images, md)
    assert not torch.allclose(on.images, md, atol=1e-4)
    # 5 windows + 1 anchor per synced step, on top of the composition's 5 per step
    assert on.window_evaluations == {"sample": 4 * 5, "sync": 2 * 6}


def test_syncdiffusion_gradient_descends_the_lpips_to_the_anchor(pipe, random_lpips):
    """One sync step with a small weight lowers the summed LPIPS of the views to the anchor view."""
    from cdgs_gen import ResamplingScheduler
    from cdgs_gen.pipelines.conditioning import RowConditioning, make_cfg_predictor
    from cdgs_gen.pipelines.panorama_body import panorama_compositor
    from cdgs_gen.pipelines.syncdiffusion import sync_guidance

    pipe._guidance_scale, pipe._guidance_rescale, pipe._cross_attention_kwargs = 1.0, 0.0, None
    cond, _ = pipe.encode_prompt("a canyon", "cpu", 1, False)
    unet_call = lambda x, t, kw: pipe.unet(x, t, return_dict=False, **kw)[0]  # noqa: E731
    predict = make_cfg_predictor(pipe, RowConditioning({"encoder_hidden_states": cond}, None, 1), unet_call)
    pipe.scheduler.set_timesteps(4)
    rs = ResamplingScheduler(pipe.scheduler)
    comp = panorama_compositor(8, 48, 16, 8, False, None)
    decode = lambda z: pipe.vae.decode(z / pipe.vae.config.scaling_factor, return_dict=False)[0]  # noqa: E731
    x = torch.randn(1, 4, 8, 48, generator=_gen())
    t = pipe.scheduler.timesteps[1]

    def total_lpips(latents):
        with torch.no_grad():
            windows = comp.split(latents)
            out = predict(windows, t, comp.rows(1))
            images = decode(rs.predict_x0(out, windows, rs.abar(1)))
            return random_lpips(images, images[2:3].expand_as(images)).sum().item()

    moved = sync_guidance(predict, comp, rs, decode, random_lpips, 1e-3, 1.0, 5)(1, t, x)
    assert not torch.equal(moved, x)
    assert total_lpips(moved) < total_lpips(x)


def test_missing_lpips_weights_give_a_helpful_error(monkeypatch):
    import lpips

    from cdgs_gen.pipelines import syncdiffusion

    def offline(*args, **kwargs):
        raise OSError("could not download vgg16")

    monkeypatch.setattr(lpips, "LPIPS", offline)
    with pytest.raises(RuntimeError, match="vgg16-397923af.pth"):
        syncdiffusion.default_lpips()


def test_tiled_decode_is_used_for_wide_panoramas_and_restored(pipe):
    seen = []
    original = pipe.vae.decode

    def spy(*args, **kwargs):
        seen.append(pipe.vae.use_tiling)
        return original(*args, **kwargs)

    pipe.vae.decode = spy
    try:
        common = dict(
            height=64, width=384, num_inference_steps=1, method="multidiffusion", num_candidates=1, output_type="pt"
        )
        tiled = pipe("a glacier", **common, decode_mode="auto", generator=_gen()).images  # 48 > 2 x 16 latent px
        full = pipe("a glacier", **common, decode_mode="full", generator=_gen()).images
    finally:
        pipe.vae.decode = original
    assert seen == [True, False]
    assert pipe.vae.use_tiling is False
    assert tiled.shape == full.shape == (1, 3, 64, 384)
    assert 0 <= tiled.min() and tiled.max() <= 1


def test_history_records_pruning_steps(pipe):
    out = pipe(
        "a bay",
        height=64,
        width=384,
        num_inference_steps=10,
        output_type="latent",
        search=CDGSConfig.paper_panorama(),
        num_candidates=3,
        max_resample=2,
        generator=_gen(),
        return_history=True,
    )
    assert [r.step for r in out.history if r.pruned] == [2, 3, 4]
    assert all(len(r.scores[0]) == 3 for r in out.history if r.pruned)
    assert out.window_evaluations["prune"] == 3 * 3 * 5 * 5  # 3 steps x 3 candidates x 5 windows x P=5


def test_default_cdgs_prunes_after_every_window_but_the_last(pipe):
    """The default search at 6 steps (the short schedule's, cdgs_gen.few_steps): windows in sequence (stride =
    window / 2: 5 windows over 48 latent columns), B=4, K=2, on 2 of the 6 levels (0.3 of the schedule, at least 2),
    pruned after each of the first four windows by one evaluation of the finished window (the noise estimate on it);
    then the winner alone harmonised from 0.75 of the schedule (level round(4.5) = 4: the last two of 6 steps) on the
    fixed grid at stride window / 4 (9 windows) with U = 2, not scored again."""
    out = pipe(
        "a bay",
        height=64,
        width=384,
        num_inference_steps=6,
        output_type="latent",
        generator=_gen(),
        return_history=True,
    )
    assert out.images.shape == (1, 4, 8, 48)
    pruned = [r for r in out.history if r.pruned]
    assert len(pruned) == 4 and all(len(r.scores[0]) == 4 for r in pruned)
    assert len(out.history) == 5 * 2 + 2  # every window's 2 steps, then the pass's two
    # B x windows x 2 levels, no resampling; + the pass's two steps at U = 2 on 9 windows
    assert out.window_evaluations["sample"] == 4 * 5 * 2 + 2 * 2 * 9
    assert out.window_evaluations["prune"] == 4 * 4 * 1  # 4 prunes x B x one evaluation
    assert out.window_evaluations["final"] == 4 * 1  # the last window scored once finished; no re-score


@pytest.mark.parametrize("method", ["multidiffusion", "cdgs"])
def test_interrupt_from_a_callback_stops_the_loop(pipe, method):
    """As in diffusers' parents: a callback that sets ``pipe._interrupt`` stops all further model calls."""
    seen = []

    def stop_after_two(p, i, t, tensors):
        seen.append(i)
        if len(seen) == 2:
            p._interrupt = True
        return tensors

    kwargs = dict(FAST, num_inference_steps=6, method=method, generator=_gen())
    full = pipe("a bay", **kwargs).window_evaluations
    out = pipe("a bay", **kwargs, callback_on_step_end=stop_after_two)
    assert len(seen) == 2
    assert sum(out.window_evaluations.values()) < sum(full.values())
    if method == "multidiffusion":  # 2 of 6 steps, 5 windows each
        assert out.window_evaluations == {"sample": 2 * 5}


def test_height_and_width_none_fall_back_to_the_model_size(pipe):
    """As on the parent: no size is the UNet's sample size (one window); a panorama is asked for by its width."""
    out = pipe("a bay", num_inference_steps=2, output_type="latent", method="multidiffusion")
    window = pipe.unet.config.sample_size  # 16 latent px
    assert out.images.shape[-2:] == (window, window)


def test_return_dict_false_returns_what_the_parent_returns(pipe):
    images, nsfw = pipe("a bay", **FAST, method="multidiffusion", generator=_gen(), return_dict=False)
    assert images.shape[0] == 1 and nsfw is None  # no safety checker in the tiny pipeline


def test_pipelines_import_lazily_from_the_package():
    import cdgs_gen

    assert cdgs_gen.CDGSPanoramaPipeline is CDGSPanoramaPipeline
    with pytest.raises(AttributeError):
        cdgs_gen.NoSuchPipeline  # noqa: B018


def test_ip_adapter_inputs_and_loaded_adapters_are_refused_clearly(pipe):
    import PIL.Image

    with pytest.raises(ValueError, match="ip_adapter_image"):
        pipe("a bay", **FAST, ip_adapter_image=PIL.Image.new("RGB", (64, 64)))
    before = pipe.unet.config.encoder_hid_dim_type
    pipe.unet.register_to_config(encoder_hid_dim_type="ip_image_proj")  # what load_ip_adapter leaves behind
    try:
        with pytest.raises(ValueError, match="unload_ip_adapter"):
            pipe("a bay", **FAST)
    finally:
        pipe.unet.register_to_config(encoder_hid_dim_type=before)


def test_one_generator_per_output_image_as_in_diffusers(pipe):
    """Two prompts, one image each, the default search (4 candidates): a list of 2 generators seeds each prompt's
    population from its own generator, so changing the second leaves the first panorama bit-identical."""
    kwargs = dict(FAST, num_inference_steps=3)
    a = pipe(["a bay", "a dune"], **kwargs, generator=[_gen(1), _gen(2)]).images
    again = pipe(["a bay", "a dune"], **kwargs, generator=[_gen(1), _gen(2)]).images
    b = pipe(["a bay", "a dune"], **kwargs, generator=[_gen(1), _gen(9)]).images
    assert torch.equal(a, again)
    assert torch.equal(a[0], b[0]) and not torch.equal(a[1], b[1])
    with pytest.raises(ValueError, match="generator"):
        pipe(["a bay", "a dune"], **kwargs, generator=[_gen(1), _gen(2), _gen(3)])


def test_a_prompt_in_a_batch_gets_what_it_gets_alone_under_cdgs(pipe):
    """diffusers' batch-single-identical check, with the default search: the batch's first panorama equals the single
    call with that prompt's generator."""
    kwargs = dict(FAST, num_inference_steps=3)
    batch = pipe(["a bay", "a dune"], **kwargs, generator=[_gen(1), _gen(2)]).images
    single = pipe("a bay", **kwargs, generator=_gen(1)).images
    assert torch.allclose(batch[:1], single, atol=1e-5)


@pytest.mark.parametrize("setting,same", [(None, True), (3.0, True), ("sampling", False)])
def test_scores_use_one_guidance_scale_whatever_the_sampler_has_at_the_end(pipe, setting, same):
    """A callback that changes the sampling guidance after the last step leaves the latents alone; the final ranking
    then scores at the call's scale (default) or a fixed one, and only ``"sampling"`` follows the changed scale (so
    there the ranking, and which candidate comes back, may change with it)."""

    def jump(p, i, t, kwargs):
        if i == p.num_timesteps - 1:
            p._guidance_scale = 20.0
        return kwargs

    kwargs = dict(**FAST, method="multidiffusion", num_candidates=3, guidance_scale=3.0)
    kwargs["inversion_guidance_scale"] = setting
    plain = pipe("a canyon", generator=_gen(), **kwargs)
    jumped = pipe("a canyon", generator=_gen(), callback_on_step_end=jump, **kwargs)
    assert plain.scores is not None
    assert torch.equal(plain.scores, jumped.scores) is same
    if same:
        assert torch.equal(plain.images, jumped.images)


def test_the_scoring_predictor_combines_the_branches_at_its_own_scale_by_hand(pipe):
    """The predictor the final ranking uses (``inversion_guidance_scale=s``): u + s (c - u) of the model's two
    branches at its fixed scale, whatever scale the sampler has now; one branch when s <= 1."""
    from cdgs_gen import WindowRows
    from cdgs_gen.pipelines.conditioning import RowConditioning, make_cfg_predictor

    torch.manual_seed(0)
    windows = torch.randn(2, 4, 8, 8)
    u_out, c_out = torch.randn(2, 4, 8, 8), torch.randn(2, 4, 8, 8)
    seen = []

    def model_call(x, t, tensors):  # the uncond rows come first, as the pipelines batch them
        seen.append(x.shape[0])
        return torch.cat([u_out, c_out]) if x.shape[0] == 4 else c_out

    conditioning = RowConditioning({"e": torch.ones(1, 3)}, {"e": torch.zeros(1, 3)}, num_candidates=2)
    rows = WindowRows(torch.tensor([0, 1]), torch.tensor([0, 0]), torch.zeros(2, 1, dtype=torch.long))
    pipe._guidance_scale, pipe._guidance_rescale = 3.0, 0.0
    for s in (9.0, 2.5):
        got = make_cfg_predictor(pipe, conditioning, model_call, guidance_scale=s)(windows, torch.tensor(10), rows)
        assert torch.allclose(got, u_out + s * (c_out - u_out), atol=1e-6), s
    assert seen == [4, 4]
    got = make_cfg_predictor(pipe, conditioning, model_call, guidance_scale=1.0)(windows, torch.tensor(10), rows)
    assert torch.equal(got, c_out) and seen[-1] == 2  # scale 1: the text branch alone, no unconditional call


@pytest.mark.parametrize("bad", [-1.0, "dynamic", True])
def test_bad_inversion_guidance_scale_is_refused(pipe, bad):
    with pytest.raises(ValueError, match="inversion_guidance_scale"):
        pipe("a canyon", **FAST, inversion_guidance_scale=bad)


def test_search_config_eta_and_history_are_kept_when_the_flat_keywords_are_left_out(pipe):
    """``eta`` and ``return_history`` are flat knobs like the others: None (the default) keeps ``search``'s value."""
    search = CDGSConfig(method="multidiffusion", num_candidates=1, eta=1.0, return_history=True)
    from_search = pipe("a canyon", generator=_gen(), search=search, **FAST)
    flat = pipe("a canyon", generator=_gen(), search=search.replace(eta=0.0, return_history=False), eta=1.0, **FAST)
    deterministic = pipe("a canyon", generator=_gen(), search=search, eta=0.0, **FAST)
    assert torch.equal(from_search.images, flat.images)
    assert not torch.allclose(from_search.images, deterministic.images)
    assert from_search.history is not None and len(from_search.history) == FAST["num_inference_steps"]
    assert flat.history is None


# -- the one resolution, through the pipeline ------------------------------------------------------------------------


def test_a_flat_knob_with_no_effect_is_refused_naming_what_would_make_it_act(pipe):
    for knob, value in (("exploration_end", 0.1), ("pruning_end", 0.9)):
        with pytest.raises(ValueError, match=rf"`{knob}`={value} has no effect: .*composition='overlap'"):
            pipe("a city", **FAST, **{knob: value})  # the default composition is sequential
    with pytest.raises(ValueError, match=r"`inversion_fraction`=0.8 has no effect: inversion_steps=auto fixes"):
        pipe("a city", **FAST, inversion_fraction=0.8)
    with pytest.raises(ValueError, match=r"`max_resample`=3 has no effect: method='multidiffusion'"):
        pipe("a city", **FAST, method="multidiffusion", max_resample=3)
    paper = CDGSConfig.paper_panorama(num_candidates=2)  # a parallel composition: they act
    out = pipe("a city", **FAST, search=paper, exploration_end=0.25, inversion_fraction=0.5, generator=_gen())
    assert out.images.shape[0] == 1


def test_a_baseline_costs_the_same_by_method_or_by_config(pipe):
    by_name = pipe("a city", **FAST, method="multidiffusion", generator=_gen())
    by_config = pipe("a city", **FAST, search=CDGSConfig(method="multidiffusion"), generator=_gen())
    assert by_name.window_evaluations == by_config.window_evaluations
    assert "final" not in by_config.window_evaluations  # one candidate: no hidden ranking of four
    assert torch.equal(by_name.images, by_config.images)


def test_num_outputs_in_a_search_is_honoured_or_refused(pipe):
    out = pipe("a city", **FAST, search=CDGSConfig(method="multidiffusion", num_outputs=2), generator=_gen())
    assert out.images.shape[0] == 2
    with pytest.raises(ValueError, match="`num_images_per_prompt`=3 and `search.num_outputs`=2 disagree"):
        pipe("a city", **FAST, search=CDGSConfig(num_outputs=2), num_images_per_prompt=3)
