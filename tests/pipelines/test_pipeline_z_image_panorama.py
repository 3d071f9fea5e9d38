"""CDGSZImagePanoramaPipeline on tiny Z-Image components (diffusers' fast-test transformer, a two-layer Qwen3 text
encoder over a locally built tokenizer, random weights). The contract suites run on it too (pipeline_kinds.py)."""

import pytest
import torch
from diffusers import ZImagePipeline

from cdgs_gen.pipelines.conditioning import masked_text_rows
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS
from cdgs_gen.pipelines.pipeline_cdgs_z_image_panorama import CDGSZImagePanoramaPipeline
from cdgs_gen.testing.tiny_qwen_components import tiny_zimage_components

COMMON = dict(num_inference_steps=4, max_sequence_length=32)


@pytest.fixture(scope="module")
def components():
    return tiny_zimage_components()


@pytest.fixture
def pipe(components):
    p = CDGSZImagePanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize(
    "guidance_scale,cfg_truncation",
    [(0.0, 1.0), (5.0, 1.0), (5.0, 0.5)],  # Turbo's no-CFG call; CFG at every step; CFG off past half the schedule
)
def test_one_window_equals_the_z_image_parent(components, guidance_scale, cfg_truncation):
    """A panorama one window wide is plain Z-Image sampling: the same float32 noise, sigmas, ``pos + s (pos - neg)``
    guidance (off where ``cfg_truncation`` says), negated velocity and decode."""
    parent = ZImagePipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSZImagePanoramaPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(
        prompt="a lighthouse",
        negative_prompt="fog",
        guidance_scale=guidance_scale,
        cfg_truncation=cfg_truncation,
        height=64,
        width=64,
        output_type="pt",
        **COMMON,
    )
    expected = parent(**kwargs, generator=_gen(2)).images
    got = ours(**kwargs, generator=_gen(2), method="multidiffusion", num_candidates=1, window_size=8).images
    assert got.shape == expected.shape == (1, 3, 64, 64)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_truncation_changes_what_guidance_does(pipe):
    """``cfg_truncation`` acts (the test above would pass on a pipeline that ignored it if it changed nothing)."""
    call = dict(prompt="a lighthouse", guidance_scale=5.0, height=32, width=128, output_type="latent", **COMMON)
    full = pipe(**call, generator=_gen()).images
    cut = pipe(**call, cfg_truncation=0.3, generator=_gen()).images
    assert (full - cut).abs().max() > 1e-4


def test_prompt_embeds_as_the_parent_takes_them_give_the_prompts_output(pipe):
    """``prompt_embeds`` / ``negative_prompt_embeds`` are the parent's lists of `(tokens, dim)` tensors, one per prompt
    and of its own length; the user's prompt list is left as it was (the parent writes its chat text into it)."""
    prompts = ["a canyon", "a long snowy mountain ridge"]
    call = dict(height=32, width=128, guidance_scale=4.0, output_type="latent", **COMMON)
    embeds, negative = pipe.encode_prompt(prompt=list(prompts), device="cpu", max_sequence_length=32)
    assert embeds[0].shape[0] != embeds[1].shape[0]  # two lengths: the rows are padded with a mask
    by_text = pipe(prompt=prompts, generator=[_gen(0), _gen(1)], **call).images
    assert prompts == ["a canyon", "a long snowy mountain ridge"]
    by_embeds = pipe(
        prompt_embeds=embeds, negative_prompt_embeds=negative, generator=[_gen(0), _gen(1)], **call
    ).images
    assert torch.allclose(by_text, by_embeds, atol=1e-6)


def test_padded_rows_keep_each_prompts_tokens_and_mark_the_rest():
    a, b = torch.randn(3, 4), torch.randn(5, 4)
    (padded,) = masked_text_rows(([a, b], None))
    rows, mask = padded["prompt_embeds"], padded["prompt_mask"]
    assert rows.shape == (2, 5, 4) and mask.sum(1).tolist() == [3, 5]
    assert torch.equal(rows[0][mask[0]], a) and torch.equal(rows[1][mask[1]], b)
    assert rows[0, 3:].abs().sum() == 0


def test_windows_see_window_sized_latents(pipe, monkeypatch):
    """Every model call gets a list of window-sized `(C, 1, h, w)` latents, one per row."""
    shapes = []
    forward = pipe.transformer.forward

    def spy(x, *a, **kw):
        shapes.extend(tuple(row.shape) for row in x)
        return forward(x, *a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    pipe(
        "a harbour", height=32, width=128, window_size=8, stride=4, method="multidiffusion", generator=_gen(), **COMMON
    )
    assert set(shapes) == {(4, 1, 4, 8)}


@pytest.mark.parametrize("method", FLOW_PANORAMA_METHODS)
def test_every_method_runs_on_a_wide_z_image_panorama(pipe, method):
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


def test_a_wide_default_call_composes_windows_unlike_one_parent_image(components, pipe):
    """At 4 windows the default searches (scores, candidates) where the parent makes one wide image."""
    out = pipe("a harbour", height=32, width=128, window_size=8, output_type="latent", generator=_gen(), **COMMON)
    assert out.scores is not None and out.window_evaluations["prune"] > 0


def test_z_image_refusals_name_the_argument(pipe):
    call = dict(prompt="x", height=32, width=128, window_size=8)
    with pytest.raises(ValueError, match="Height must be divisible by 16"):
        pipe.validate_call(**{**call, "height": 40})
    with pytest.raises(ValueError, match="`cfg_normalization` must be False, got 1.5"):
        pipe.validate_call(**call, cfg_normalization=1.5)
    with pytest.raises(ValueError, match="`prompt_layout` must be 'batch' on Z-Image"):
        pipe.validate_call(**{**call, "prompt": ["a", "b"]}, prompt_layout="width")
    with pytest.raises(ValueError, match="`prompt_embeds` must be a list of \\(tokens, dim\\) tensors"):
        pipe.validate_call(**{**call, "prompt": None}, prompt_embeds=torch.zeros(1, 4, 16), guidance_scale=0.0)
    with pytest.raises(ValueError, match="`negative_prompt_embeds` must also be provided"):
        pipe.validate_call(**{**call, "prompt": None}, prompt_embeds=[torch.zeros(4, 16)])
    with pytest.raises(ValueError, match="callback_on_step_end_tensor_inputs"):
        pipe.validate_call(**call, callback_on_step_end_tensor_inputs=["noise_pred"])
