"""CDGSSD3PanoramaPipeline on tiny SD3 components (random weights, tokenizers built locally)."""

import pytest
import torch
from diffusers import StableDiffusion3Pipeline

from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS
from cdgs_gen.pipelines.pipeline_cdgs_sd3_panorama import CDGSSD3PanoramaPipeline
from cdgs_gen.testing.tiny_components import tiny_sd3_components

# tiny SD3: VAE factor 8, 4 latent channels, patch size 2


@pytest.fixture(scope="module")
def components(tmp_path_factory):
    return tiny_sd3_components(tmp_path_factory.mktemp("tiny_sd3"))


@pytest.fixture
def pipe(components):
    p = CDGSSD3PanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


COMMON = dict(num_inference_steps=4, max_sequence_length=16)


@pytest.mark.parametrize("guidance_scale", [1.0, 5.0])
def test_one_window_equals_the_sd3_parent(components, guidance_scale):
    """A panorama one window wide is plain SD3 sampling: the same noise, schedule (static shift 3), true CFG over the
    three encoders' embeddings, steps and decode."""
    parent = StableDiffusion3Pipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSSD3PanoramaPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(
        prompt="a lighthouse",
        negative_prompt="fog",
        guidance_scale=guidance_scale,
        height=64,
        width=64,
        output_type="pt",
        **COMMON,
    )
    expected = parent(**kwargs, generator=_gen(2)).images
    got = ours(**kwargs, generator=_gen(2), method="multidiffusion", num_candidates=1, window_size=8).images
    assert got.shape == expected.shape == (1, 3, 64, 64)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_windows_see_window_sized_latents(pipe, monkeypatch):
    """Every model call gets latents of one window (the patch embedding then crops its positions to that size)."""
    shapes = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        shapes.append(tuple(kw["hidden_states"].shape[1:]))
        return forward(*a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    pipe(
        "a harbour", height=32, width=128, window_size=8, stride=4, method="multidiffusion", generator=_gen(), **COMMON
    )
    assert set(shapes) == {(4, 4, 8)}


@pytest.mark.parametrize("method", FLOW_PANORAMA_METHODS)
def test_every_method_runs_on_a_wide_sd3_panorama(pipe, method):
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


def test_sd3_refusals_name_the_argument(pipe):
    with pytest.raises(ValueError, match="a multiple of 2"):
        pipe.validate_call(prompt="x", height=32, width=128, window_size=5)
    with pytest.raises(ValueError, match="`prompt_3` must be None or a list as long as `prompt`"):
        pipe.validate_call(prompt=["a", "b"], prompt_3="c", prompt_layout="width", height=32, width=128, window_size=8)
