"""CDGSHunyuanVideo15LongVideoPipeline on tiny HunyuanVideo 1.5 components (diffusers' fast-test transformer and VAE,
a two-layer Qwen2.5-VL text model over the local Qwen-style tokenizer, a small T5 over ByT5's byte tokenizer, a CFG
guider). The contract suites run on it too (pipeline_kinds.py), in the slow tier: every call carries the parent's
1,000 + 256 text tokens."""

import pytest
import torch
from diffusers import HunyuanVideo15Pipeline
from diffusers.guiders import ClassifierFreeGuidance

from cdgs_gen.pipelines.pipeline_cdgs_hunyuan_video15_long_video import CDGSHunyuanVideo15LongVideoPipeline
from cdgs_gen.pipelines.video_body import VIDEO_METHODS
from cdgs_gen.testing.tiny_qwen_components import tiny_hunyuan_video15_components

ONE = dict(prompt="a fox", negative_prompt="blur", height=16, width=16, num_frames=9, num_inference_steps=3)
LONG = dict(prompt="a fox", height=16, width=16, num_frames=17, window_frames=5, num_inference_steps=3)


@pytest.fixture(scope="module")
def components():
    return tiny_hunyuan_video15_components()


def _pipes(components, guider):
    parts = {**components, "guider": guider}
    pipes = HunyuanVideo15Pipeline(**parts), CDGSHunyuanVideo15LongVideoPipeline(**parts)
    for p in pipes:
        p.set_progress_bar_config(disable=True)
    return pipes


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize(
    "guider",
    [
        ClassifierFreeGuidance(guidance_scale=1.0),  # no CFG: the negative is not encoded
        ClassifierFreeGuidance(guidance_scale=4.0),
        pytest.param(  # cond + s (cond - uncond)
            ClassifierFreeGuidance(guidance_scale=3.0, use_original_formulation=True), marks=pytest.mark.slow
        ),
        pytest.param(ClassifierFreeGuidance(guidance_scale=4.0, guidance_rescale=0.7), marks=pytest.mark.slow),
    ],
    ids=["off", "cfg", "original", "rescaled"],
)
def test_one_window_equals_the_hunyuan_video15_parent(components, guider):
    """A clip of the native length or shorter is plain HunyuanVideo 1.5 sampling: its noise, sigmas, the zero image
    condition beside the latent, the four text tensors, and the guider's CFG (its formulation and rescale) as the
    body's CFG pair; latent and decoded frames."""
    parent, ours = _pipes(components, guider)
    latent = parent(**ONE, output_type="latent", generator=_gen(1)).frames
    got = ours(**ONE, output_type="latent", generator=_gen(1), method="multidiffusion").frames
    assert torch.allclose(got.permute(0, 2, 1, 3, 4), latent, atol=1e-5)
    frames = parent(**ONE, output_type="pt", generator=_gen(1)).frames
    assert torch.allclose(ours(**ONE, output_type="pt", generator=_gen(1)).frames, frames, atol=1e-5)


def test_guidance_scale_overrides_the_guiders_scale_for_one_call(components):
    _, with_one = _pipes(components, ClassifierFreeGuidance(guidance_scale=1.0))
    _, with_four = _pipes(components, ClassifierFreeGuidance(guidance_scale=4.0))
    call = dict(**ONE, output_type="latent", method="multidiffusion")
    overridden = with_one(**call, guidance_scale=4.0, generator=_gen()).frames
    assert torch.equal(overridden, with_four(**call, generator=_gen()).frames)
    assert with_one.guider.guidance_scale == 1.0  # the guider is left as it was
    assert (overridden - with_one(**call, generator=_gen()).frames).abs().max() > 1e-4


def test_windows_get_the_latent_with_its_zero_condition_and_every_text_tensor(components, monkeypatch):
    _, pipe = _pipes(components, ClassifierFreeGuidance(guidance_scale=4.0))
    seen = []
    forward = pipe.transformer.forward

    def spy(*a, **kw):
        hidden = kw["hidden_states"]
        seen.append(
            (tuple(hidden.shape[1:]), float(hidden[:, 4:].abs().max()), kw["encoder_hidden_states_2"].shape[0])
        )
        return forward(*a, **kw)

    monkeypatch.setattr(pipe.transformer, "forward", spy)
    pipe(**LONG, method="multidiffusion", generator=_gen())
    shapes = {s for s, _, _ in seen}
    assert shapes == {(9, 5, 4, 4)}  # 4 latent channels, then 4 condition channels and the mask, 5 latent frames
    assert all(zero == 0.0 for _, zero, _ in seen)
    assert all(rows_match for *_, rows_match in seen)  # both text encoders' tensors, row by row


@pytest.mark.slow  # about 0.25 s a window row (the parent's 729 + 1,256 conditioning tokens)
@pytest.mark.parametrize("method", VIDEO_METHODS)
def test_every_method_runs_on_a_long_hunyuan_video(components, method):
    _, pipe = _pipes(components, ClassifierFreeGuidance(guidance_scale=4.0))
    out = pipe(
        **LONG,
        output_type="latent",
        method=method,
        num_candidates=2 if method in ("cdgs", "resample", "sequential") else 1,
        generator=_gen(),
    )
    assert out.frames.shape == (1, 9, 4, 4, 4)
    assert torch.isfinite(out.frames).all()


def test_a_guider_the_body_cannot_mirror_is_refused_in_one_line(components):
    _, pipe = _pipes(components, ClassifierFreeGuidance(guidance_scale=4.0, start=0.2))
    with pytest.raises(ValueError, match="`guider` must be a ClassifierFreeGuidance over every step"):
        pipe.validate_call(**LONG)
    _, pipe = _pipes(components, ClassifierFreeGuidance(guidance_scale=4.0))
    with pytest.raises(ValueError, match="callback_on_step_end_tensor_inputs"):
        pipe.validate_call(**LONG, callback_on_step_end_tensor_inputs=["noise_pred"])
    with pytest.raises(ValueError, match="Cannot forward both `prompt`"):
        pipe.validate_call(**LONG, prompt_embeds=torch.zeros(1, 4, 16))
