"""CDGSFlux2PanoramaPipeline on tiny FLUX.2 [dev] components (diffusers' fast-test transformer with its guidance
embedding, the tiny FLUX.2 VAE, diffusers' one-layer Mistral 3 text encoder behind a Pixtral processor over a locally
built tokenizer). The latent layout is FLUX.2 [klein]'s, tested there; the contract suites run on it too."""

import pytest
import torch
from diffusers import Flux2Pipeline

from cdgs_gen.pipelines.pipeline_cdgs_flux2_panorama import CDGSFlux2PanoramaPipeline
from cdgs_gen.testing.tiny_flux2_components import tiny_flux2_components

COMMON = dict(num_inference_steps=4, max_sequence_length=512, text_encoder_out_layers=(1,))
WIDE = dict(height=8, width=32, window_size=8, stride=4)


@pytest.fixture(scope="module")
def components():
    return tiny_flux2_components()


@pytest.fixture
def pipe(components):
    p = CDGSFlux2PanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("guidance_scale", [1.0, 4.0])
def test_one_window_equals_the_flux2_parent(components, guidance_scale):
    """One window is plain FLUX.2 [dev] sampling (the guidance embedding, the empirical shift, the decode); the
    latent output is the body's unpatchified one, which is the parent's packed tokens laid out."""
    parent = Flux2Pipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSFlux2PanoramaPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a lighthouse", guidance_scale=guidance_scale, height=16, width=16, **COMMON)
    expected = parent(**kwargs, output_type="pt", generator=_gen(2)).images
    got = ours(**kwargs, output_type="pt", generator=_gen(2), method="multidiffusion", num_candidates=1).images
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()
    tokens = parent(**kwargs, output_type="latent", generator=_gen(2)).images
    latent = ours(**kwargs, output_type="latent", generator=_gen(2), method="multidiffusion", num_candidates=1).images
    laid_out = parent._unpatchify_latents(tokens.transpose(1, 2).reshape(1, 4, 8, 8))
    assert torch.allclose(latent, laid_out, atol=1e-5)


def test_the_guidance_embedding_is_read_at_every_call(pipe):
    """The guidance scale reaches the transformer's guidance embedding (no CFG batch), and a step-end callback that
    changes it changes the result."""
    seen = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        seen.append((kw["hidden_states"].shape[0], float(kw["guidance"][0])))
        return forward(*a, **kw)

    pipe.transformer.forward = spy
    try:
        pipe(prompt="a harbour", guidance_scale=2.5, method="multidiffusion", generator=_gen(), **WIDE, **COMMON)
    finally:
        del pipe.transformer.forward
    assert {g for _, g in seen} == {2.5}

    def raise_guidance(p, i, t, kwargs):
        p._guidance_scale = 8.0
        return kwargs

    call = dict(
        prompt="a harbour", guidance_scale=2.5, output_type="latent", method="multidiffusion", **WIDE, **COMMON
    )
    plain = pipe(**call, generator=_gen()).images
    changed = pipe(**call, generator=_gen(), callback_on_step_end=raise_guidance).images
    assert (plain - changed).abs().max() > 1e-4


def test_a_wide_default_call_composes_and_refuses_reference_images(pipe):
    out = pipe(prompt="a harbour", output_type="latent", generator=_gen(), **WIDE, **COMMON)
    assert out.images.shape == (1, 1, 8, 32) and out.scores is not None and out.window_evaluations["prune"] > 0
    with pytest.raises(ValueError, match="`image` \\(FLUX.2's reference images\\) is not offered"):
        pipe.validate_call(image="a harbour", prompt="x", **WIDE)
    with pytest.raises(ValueError, match="Cannot forward both `prompt`"):
        pipe.validate_call(prompt="x", prompt_embeds=torch.zeros(1, 4, 16), **WIDE)
