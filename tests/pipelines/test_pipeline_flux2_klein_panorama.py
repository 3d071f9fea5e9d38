"""CDGSFlux2KleinPanoramaPipeline on tiny FLUX.2 [klein] components (diffusers' fast-test transformer and VAE, a
two-layer Qwen3 text encoder over a locally built tokenizer, random weights; the VAE's batch-norm statistics set so
that they act). The contract suites run on it too (pipeline_kinds.py)."""

import pytest
import torch
from diffusers import Flux2KleinPipeline

from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS
from cdgs_gen.pipelines.pipeline_cdgs_flux2_klein_panorama import CDGSFlux2KleinPanoramaPipeline
from cdgs_gen.testing.tiny_flux2_components import tiny_flux2_klein_components

COMMON = dict(num_inference_steps=4, max_sequence_length=64, text_encoder_out_layers=(1,))
WIDE = dict(height=8, width=32, window_size=8, stride=4)  # 1 px per latent px: 7 windows


@pytest.fixture(scope="module")
def components():
    return tiny_flux2_klein_components()


@pytest.fixture
def pipe(components):
    p = CDGSFlux2KleinPanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("guidance_scale,distilled", [(1.0, False), (4.0, False), (4.0, True)])
@pytest.mark.parametrize("output_type", ["latent", "pt"])
def test_one_window_equals_the_flux2_klein_parent(components, guidance_scale, distilled, output_type):
    """A panorama one window wide is plain FLUX.2 [klein] sampling: the patchified noise, the empirical shift of the
    window's tokens and steps, CFG against the empty prompt (none on a step-distilled checkpoint), 4D ids, and the
    parent's de-normalised latent and decode."""
    parts = {**components, "is_distilled": distilled}
    parent = Flux2KleinPipeline(**parts)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSFlux2KleinPanoramaPipeline(**parts)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a lighthouse", guidance_scale=guidance_scale, height=16, width=16, output_type=output_type)
    expected = parent(**kwargs, **COMMON, generator=_gen(2)).images
    got = ours(**kwargs, **COMMON, generator=_gen(2), method="multidiffusion", num_candidates=1).images
    assert got.shape == expected.shape
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_the_returned_latent_undoes_the_batch_norm_per_patchified_channel(pipe):
    z = torch.randn(1, 1, 4, 6)
    out = pipe._returned_latents(z)
    bn = pipe.vae.bn
    patches = pipe._patchify_latents(z)
    std = torch.sqrt(bn.running_var + pipe.vae.config.batch_norm_eps).view(1, -1, 1, 1)
    assert torch.allclose(pipe._patchify_latents(out), patches * std + bn.running_mean.view(1, -1, 1, 1))
    assert not torch.allclose(out, z)  # the tiny VAE's statistics are not the identity


def test_cfg_and_the_distilled_flag_act_on_a_wide_panorama(components):
    """guidance_scale > 1 changes the panorama on a base checkpoint and nothing on a step-distilled one."""
    outs = {}
    for distilled in (False, True):
        pipe = CDGSFlux2KleinPanoramaPipeline(**{**components, "is_distilled": distilled})
        pipe.set_progress_bar_config(disable=True)
        for g in (1.0, 4.0):
            call = dict(prompt="a canyon", guidance_scale=g, output_type="latent", **WIDE, **COMMON)
            outs[distilled, g] = pipe(**call, generator=_gen()).images
    assert (outs[False, 1.0] - outs[False, 4.0]).abs().max() > 1e-3
    assert torch.equal(outs[True, 1.0], outs[True, 4.0])


def test_prompt_embeds_give_the_prompts_output_in_a_batch(pipe):
    prompts = ["a canyon", "a long snowy mountain ridge"]
    call = dict(guidance_scale=3.0, output_type="latent", **WIDE, **COMMON)
    embeds, _ = pipe.encode_prompt(prompts, device="cpu", max_sequence_length=64, text_encoder_out_layers=(1,))
    by_text = pipe(prompt=prompts, generator=[_gen(0), _gen(1)], **call).images
    by_embeds = pipe(prompt_embeds=embeds, generator=[_gen(0), _gen(1)], **call).images
    assert torch.allclose(by_text, by_embeds, atol=1e-6)
    alone = pipe(prompt=prompts[1], generator=_gen(1), **call).images
    assert torch.allclose(by_text[1:], alone, atol=1e-5)


def test_windows_see_window_sized_token_sequences_with_window_local_ids(pipe, monkeypatch):
    seen = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        ids = kw["img_ids"]
        seen.append((tuple(kw["hidden_states"].shape[1:]), int(ids[..., 1].max()), int(ids[..., 2].max())))
        return forward(*a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    pipe(prompt="a harbour", method="multidiffusion", generator=_gen(), **WIDE, **COMMON)
    assert set(seen) == {((16, 4), 3, 3)}  # 4 x 4 tokens of 4 channels, rows and columns from the window's corner


@pytest.mark.parametrize("method", FLOW_PANORAMA_METHODS)
def test_every_method_runs_on_a_wide_flux2_klein_panorama(pipe, method):
    out = pipe(
        prompt="a harbour",
        output_type="latent",
        method=method,
        num_candidates=2 if method in ("cdgs", "resample", "sequential") else 1,
        generator=_gen(),
        **WIDE,
        **COMMON,
    )
    assert out.images.shape == (1, 1, 8, 32)
    assert torch.isfinite(out.images).all()


def test_a_wide_default_call_composes_windows(pipe):
    out = pipe(prompt="a harbour", output_type="latent", generator=_gen(), **WIDE, **COMMON)
    assert out.scores is not None and out.window_evaluations["prune"] > 0


def test_flux2_klein_refusals_name_the_argument(pipe):
    call = dict(prompt="x", height=8, width=32, window_size=8)
    with pytest.raises(ValueError, match="Cannot forward both `prompt`"):
        pipe.validate_call(**call, prompt_embeds=torch.zeros(1, 4, 16))
    with pytest.raises(ValueError, match="`image` \\(FLUX.2's reference images\\) is not offered.*got str \\(pass"):
        pipe.validate_call(image="a harbour", **{k: v for k, v in call.items() if k != "prompt"}, prompt="x")
    embeds = torch.zeros(1, 4, 16)
    with pytest.raises(ValueError, match="`negative_prompt_embeds` must have the tokens and width"):
        pipe.validate_call(
            **{**call, "prompt": None}, prompt_embeds=embeds, negative_prompt_embeds=torch.zeros(1, 5, 16)
        )
    with pytest.raises(ValueError, match="`prompt_layout` must be 'batch'"):
        pipe.validate_call(**{**call, "prompt": ["a", "b"]}, prompt_layout="width")
    with pytest.raises(ValueError, match="callback_on_step_end_tensor_inputs"):
        pipe.validate_call(**call, callback_on_step_end_tensor_inputs=["noise_pred"])
