"""CDGSFluxPanoramaPipeline on tiny FLUX components (random weights, tokenizers built locally)."""

import pytest
import torch
from diffusers import FluxPipeline

from cdgs_gen.pipelines.pipeline_cdgs_flux_panorama import FLOW_PANORAMA_METHODS, CDGSFluxPanoramaPipeline
from cdgs_gen.testing.tiny_components import tiny_flux_components

# tiny FLUX: VAE factor 8, 4 latent channels (16 per 2 x 2 token); 32 px = 4 latent px = 2 x 2 tokens


@pytest.fixture(scope="module", params=[True, False], ids=["dev", "schnell"])
def components(request, tmp_path_factory):
    return tiny_flux_components(tmp_path_factory.mktemp("tiny_flux"), guidance_embeds=request.param)


@pytest.fixture
def pipe(components):
    p = CDGSFluxPanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


COMMON = dict(num_inference_steps=4, guidance_scale=3.5, max_sequence_length=16)


def test_one_window_equals_the_flux_parent(components):
    """A panorama exactly one window wide is plain FLUX sampling: the same noise (drawn unpacked, then packed), the
    same shifted schedule (mu of the window's sequence length = the image's), the same guidance embedding and steps,
    the same decode."""
    parent = FluxPipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSFluxPanoramaPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a lighthouse", height=64, width=64, output_type="pt", **COMMON)
    expected = parent(**kwargs, generator=_gen(2)).images
    got = ours(**kwargs, generator=_gen(2), method="multidiffusion", num_candidates=1, window_size=8).images
    assert got.shape == expected.shape == (1, 3, 64, 64)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_true_cfg_one_window_equals_the_parent(components):
    parent = FluxPipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSFluxPanoramaPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(
        prompt="a lighthouse",
        negative_prompt="fog",
        true_cfg_scale=4.0,
        height=64,
        width=64,
        output_type="pt",
        **COMMON,
    )
    expected = parent(**kwargs, generator=_gen(3)).images
    got = ours(**kwargs, generator=_gen(3), method="multidiffusion", num_candidates=1, window_size=8).images
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()
    plain = ours(**{**kwargs, "true_cfg_scale": 1.0}, generator=_gen(3), method="multidiffusion", window_size=8)
    assert not torch.allclose(plain.images, got, atol=1e-3)  # the negative branch did act


def test_windows_are_packed_with_window_local_positions(pipe, monkeypatch):
    """Every model call sees img_ids of one window (rows 0..h/2-1, columns 0..w/2-1), never panorama coordinates,
    and a sequence of one window's tokens."""
    seen = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        seen.append((kw["hidden_states"].shape, kw["img_ids"].clone()))
        return forward(*a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    kwargs = dict(height=32, width=128, window_size=8, stride=4, method="multidiffusion", output_type="latent")
    pipe("a harbour", generator=_gen(), **kwargs, **COMMON)
    assert seen
    for shape, ids in seen:
        assert shape[1] == (4 // 2) * (8 // 2)  # 2 x 4 tokens: a 4 x 8 latent window
        assert int(ids[:, 1].max()) == 1 and int(ids[:, 2].max()) == 3 and int(ids[:, 0].abs().max()) == 0


def test_the_shift_is_computed_for_the_window_not_the_panorama(pipe):
    """The dynamic shift mu follows the window's token count: a wider panorama of the same windows has the same
    schedule, a larger window a different one."""
    from cdgs_gen import ResamplingScheduler

    def levels(**kw):
        pipe("a harbour", height=32, generator=_gen(), output_type="latent", method="multidiffusion", **COMMON, **kw)
        return ResamplingScheduler(pipe.scheduler).adapter.abar_at.clone()

    narrow, wide = levels(width=64, window_size=4), levels(width=256, window_size=4)
    assert torch.equal(narrow, wide)
    assert not torch.equal(narrow, levels(width=256, window_size=16))


@pytest.mark.parametrize("method", [m for m in FLOW_PANORAMA_METHODS if m != "syncdiffusion"])
def test_every_method_runs_on_a_wide_flux_panorama(pipe, method):
    out = pipe(
        "a harbour",
        height=32,
        width=128,
        window_size=8,
        stride=4,
        output_type="latent",
        method=method,
        num_candidates=2 if method in ("cdgs", "resample", "sequential") else 1,
        generator=_gen(),
        **COMMON,
    )
    assert out.images.shape == (1, 4, 4, 16)
    assert torch.isfinite(out.images).all()
    assert out.window_evaluations["sample"] > 0


def test_paper_preset_anchors_regions_and_circular(pipe):
    from cdgs_gen import CDGSConfig

    image = torch.rand(3, 32, 32)
    out = pipe(
        ["a harbour", "a lighthouse"],
        prompt_layout="width",
        height=32,
        width=128,
        window_size=8,
        stride=4,
        circular_padding=True,
        image=image,
        image_position="center",
        search=CDGSConfig.paper_panorama(num_candidates=2, max_resample=2),
        output_type="pt",
        generator=_gen(),
        **COMMON,
    )
    assert out.images.shape == (1, 3, 32, 128)
    assert torch.isfinite(out.images).all()


def test_flux_refusals_name_the_argument(pipe):
    with pytest.raises(ValueError, match="`window_size` must be a positive int \\(latent pixels, a multiple of 2\\)"):
        pipe.validate_call(prompt="x", height=32, width=128, window_size=7)
    with pytest.raises(ValueError, match="`true_cfg_scale` must be a finite number >= 1"):
        pipe.validate_call(prompt="x", height=32, width=128, window_size=8, true_cfg_scale=0.5)
    with pytest.raises(ValueError, match="method"):
        pipe.validate_call(prompt="x", height=32, width=128, window_size=8, method="syncdiffusion")
