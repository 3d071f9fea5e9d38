import warnings

import numpy as np
import pytest
import torch
from diffusers import PNDMScheduler

from cdgs_gen.eval.tiny_components import tiny_sd_components
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline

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
    out = pipe(
        "a beach", **FAST, method=method, num_candidates=3, num_images_per_prompt=2, max_resample=2, generator=_gen()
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


def test_guidance_rescale_applies(pipe):
    base = pipe("a city", **FAST, method="multidiffusion", num_candidates=1, generator=_gen()).images
    rescaled = pipe(
        "a city", **FAST, method="multidiffusion", num_candidates=1, guidance_rescale=0.7, generator=_gen()
    ).images
    assert not torch.allclose(base, rescaled, atol=1e-4)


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
        (dict(width=64), "wider than the panorama"),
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


def test_unsupported_scheduler_is_refused(components):
    comps = dict(components)
    comps["scheduler"] = PNDMScheduler.from_config(components["scheduler"].config)
    pipe = CDGSPanoramaPipeline(**comps)
    with pytest.raises(ValueError, match="DDIMScheduler"):
        pipe("a sea", **FAST)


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
    file = Path(__file__).resolve().parents[1] / "pipelines" / "pipeline_cdgs_panorama.py"
    loaded = DiffusionPipeline.from_pretrained(tmp_path / "saved", custom_pipeline=str(file), trust_remote_code=True)
    assert type(loaded).__name__ == "CDGSPanoramaPipeline"
    loaded.set_progress_bar_config(disable=True)
    out = loaded("a hill", **FAST, method="multidiffusion", num_candidates=1, generator=_gen())
    assert out.images.shape == (1, 4, 8, 48)
