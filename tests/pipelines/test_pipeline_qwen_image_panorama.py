"""CDGSQwenImagePanoramaPipeline on tiny Qwen-Image components (diffusers' fast-test transformer and VAE, a two-layer
Qwen2.5-VL text encoder over a locally built tokenizer, random weights, Qwen-Image's real scheduler config). The
contract suites run on it too (pipeline_kinds.py)."""

import numpy as np
import pytest
import torch
from diffusers import QwenImagePipeline

from cdgs_gen.pipelines.conditioning import masked_text_rows
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS
from cdgs_gen.pipelines.panorama_body import PlacedImage, vae_encode
from cdgs_gen.pipelines.pipeline_cdgs_qwen_image_panorama import CDGSQwenImagePanoramaPipeline
from cdgs_gen.testing.tiny_qwen_components import tiny_qwen_image_components

# the parent keeps max_sequence_length tokens after dropping 34 (the real tokenizer's system prompt): the stand-in
# tokenizer is character-level, so it needs a long window to reach the prompt (see pipeline_kinds.py)
COMMON = dict(num_inference_steps=4, max_sequence_length=256)
CFG = dict(negative_prompt="blurry, dark", true_cfg_scale=4.0)


@pytest.fixture(scope="module")
def components():
    return tiny_qwen_image_components()


@pytest.fixture
def pipe(components):
    p = CDGSQwenImagePanoramaPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("cfg", [{}, CFG], ids=["no-cfg", "true-cfg"])
def test_one_window_equals_the_qwen_image_parent(components, cfg):
    """A panorama one window wide is plain Qwen-Image sampling: the same noise, the window's dynamic shift with the
    terminal stretch, true CFG with its per-token rescale (a prompt and a negative of different lengths, padded and
    masked to batch), the packed 2 x 2 tokens and the one-frame VAE decode."""
    parent = QwenImagePipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSQwenImagePanoramaPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(prompt="a lighthouse", height=64, width=64, output_type="pt", **cfg, **COMMON)
    expected = parent(**kwargs, generator=_gen(2)).images
    got = ours(**kwargs, generator=_gen(2), method="multidiffusion", num_candidates=1).images
    assert got.shape == expected.shape == (1, 3, 64, 64)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


def test_the_rescale_is_the_parents_per_token_norm(pipe):
    """On the unpacked latent, each token is a 2 x 2 patch of every channel: the guided output takes the text
    branch's norm there (the parent's ``comb * |cond| / |comb|`` over the packed channels)."""
    guided, text = torch.randn(2, 4, 6, 8), torch.randn(2, 4, 6, 8)
    out = pipe._renormalize_guided(guided, text)
    packed = [pipe._pack_latents(x, 2, 4, 6, 8) for x in (guided, text, out)]
    expected = packed[0] * packed[1].norm(dim=-1, keepdim=True) / packed[0].norm(dim=-1, keepdim=True)
    assert torch.allclose(packed[2], expected, atol=1e-6)
    assert not torch.allclose(out, guided)


def test_true_cfg_changes_the_panorama_and_needs_a_negative_prompt(pipe):
    """Without a negative prompt the default true_cfg_scale of 4 runs no CFG (as on the parent): the result is the
    positive branch's, the same as true_cfg_scale=1 with a negative prompt."""
    call = dict(prompt="a canyon", height=32, width=128, window_size=8, output_type="latent", **COMMON)
    plain = pipe(**call, generator=_gen()).images
    off = pipe(**call, negative_prompt="fog", true_cfg_scale=1.0, generator=_gen()).images
    guided = pipe(**call, **CFG, generator=_gen()).images
    assert torch.equal(plain, off)
    assert (plain - guided).abs().max() > 1e-3


def test_prompt_embeds_and_masks_as_the_parent_takes_them_give_the_prompts_output(pipe):
    """``prompt_embeds`` with its ``prompt_embeds_mask`` (padded rows of a batch of prompts of two lengths) give what
    the prompts give; a negative prompt for the batch is shared by both."""
    prompts = ["a canyon", "a long snowy mountain ridge at dawn"]
    call = dict(height=32, width=128, window_size=8, true_cfg_scale=3.0, output_type="latent", **COMMON)
    embeds, mask = pipe.encode_prompt(prompts, device="cpu", max_sequence_length=256)
    negative, negative_mask = pipe.encode_prompt("fog", device="cpu", max_sequence_length=256)
    assert mask is not None and not bool(mask.all())  # two lengths: padded with a mask
    by_text = pipe(prompt=prompts, negative_prompt="fog", generator=[_gen(0), _gen(1)], **call).images
    by_embeds = pipe(
        prompt_embeds=embeds,
        prompt_embeds_mask=mask,
        negative_prompt_embeds=negative,
        negative_prompt_embeds_mask=negative_mask,
        generator=[_gen(0), _gen(1)],
        **call,
    ).images
    assert torch.allclose(by_text, by_embeds, atol=1e-6)
    alone = pipe(prompt=prompts[1], negative_prompt="fog", generator=_gen(1), **call).images
    assert torch.allclose(by_text[1:], alone, atol=1e-5)  # a batch gives each prompt what it gets alone


def test_padding_keeps_the_tokens_and_masks_the_rest():
    """A CFG pair of 3 and 5 tokens: both padded to 5 with masked zeros, a given mask kept, None meaning all."""
    embeds, longer = torch.randn(2, 3, 4), torch.randn(2, 5, 4)
    short, long = masked_text_rows((embeds, None), (longer, torch.tensor([[1, 1, 1, 1, 0], [1] * 5])))
    rows, mask = short["prompt_embeds"], short["prompt_mask"]
    assert rows.shape == (2, 5, 4) and mask.sum(1).tolist() == [3, 3]
    assert torch.equal(rows[:, :3], embeds) and rows[:, 3:].abs().sum() == 0
    assert torch.equal(long["prompt_embeds"], longer)
    assert long["prompt_mask"].tolist() == [[True, True, True, True, False], [True] * 5]


def test_windows_see_window_sized_token_sequences_at_window_local_positions(pipe, monkeypatch):
    """Every model call gets `(rows, h / 2 * w / 2, 4 C)` packed tokens of one window and that window's shape."""
    seen = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        seen.append((tuple(kw["hidden_states"].shape[1:]), {tuple(s[0]) for s in kw["img_shapes"]}))
        return forward(*a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    pipe(
        "a harbour", height=32, width=128, window_size=8, stride=4, method="multidiffusion", generator=_gen(), **COMMON
    )
    assert {s for s, _ in seen} == {(16, 16)} and all(shapes == {(1, 4, 4)} for _, shapes in seen)


@pytest.mark.parametrize("method", FLOW_PANORAMA_METHODS)
def test_every_method_runs_on_a_wide_qwen_image_panorama(pipe, method):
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
        **CFG,
        **COMMON,
    )
    assert out.images.shape == (1, 4, 8, 32)
    assert torch.isfinite(out.images).all()


def test_a_wide_default_call_composes_windows(pipe):
    out = pipe("a harbour", height=32, width=128, window_size=8, output_type="latent", generator=_gen(), **COMMON)
    assert out.scores is not None and out.window_evaluations["prune"] > 0


def test_an_image_is_kept_in_the_panorama_through_the_one_frame_vae(pipe):
    """Outpainting: the placed image's latents (encoded as one video frame, normalised by the VAE's mean and std)
    are held, so the panorama's latent there is the image's encoding."""
    rng = np.random.default_rng(0)
    photo = (rng.random((32, 32, 3)) * 255).astype(np.uint8)
    out = pipe(
        "a harbour",
        height=32,
        width=128,
        window_size=8,
        image=photo,
        image_position="left",
        output_type="latent",
        generator=_gen(),
        **COMMON,
    )
    pixels = torch.from_numpy(photo).permute(2, 0, 1)[None].float() / 127.5 - 1
    expected = vae_encode(pipe.vae, PlacedImage(pixels, 0, 0).pixels)
    assert torch.allclose(out.images[..., :8], expected, atol=1e-5)


def test_qwen_image_refusals_name_the_argument(pipe):
    call = dict(prompt="x", height=32, width=128, window_size=8)
    with pytest.raises(ValueError, match="Cannot forward both `prompt`"):
        pipe.validate_call(**call, prompt_embeds=torch.zeros(1, 4, 16))
    with pytest.raises(ValueError, match="`max_sequence_length` cannot be greater than 1024"):
        pipe.validate_call(**call, max_sequence_length=2048)
    with pytest.raises(ValueError, match="`true_cfg_scale` must be a finite number"):
        pipe.validate_call(**call, true_cfg_scale=float("nan"))
    with pytest.raises(ValueError, match="`prompt_layout` must be 'batch' on Qwen-Image"):
        pipe.validate_call(**{**call, "prompt": ["a", "b"]}, prompt_layout="width")
    with pytest.raises(ValueError, match="callback_on_step_end_tensor_inputs"):
        pipe.validate_call(**call, callback_on_step_end_tensor_inputs=["noise_pred"])
    with pytest.raises(ValueError, match="`guidance_scale` must be a finite number"):
        pipe.validate_call(**call, guidance_scale="high")


def test_an_off_grid_size_is_rounded_down_as_the_parent_does(pipe):
    args, _ = pipe.resolve_call(prompt="x", height=36, width=130, window_size=8)
    assert (args.height, args.width) == (32, 128)
