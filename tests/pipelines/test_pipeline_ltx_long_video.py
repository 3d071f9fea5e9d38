"""CDGSLTXLongVideoPipeline on tiny LTX-Video components (random weights, a tokenizer built locally)."""

import pytest
import torch
from diffusers import LTXPipeline

from cdgs_gen.pipelines.pipeline_cdgs_ltx_long_video import CDGSLTXLongVideoPipeline
from cdgs_gen.testing.tiny_components import tiny_ltx_components

# tiny LTX: 4x temporal, 4x spatial VAE; 32 x 32 px frames = 8 x 8 latent px; 9 frames = 3 latent frames


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


COMMON = dict(height=32, width=32, num_inference_steps=4, max_sequence_length=16, output_type="pt")


@pytest.fixture(scope="module")
def components():
    return tiny_ltx_components()


@pytest.fixture
def pipe(components):
    p = CDGSLTXLongVideoPipeline(**components)
    p.set_progress_bar_config(disable=True)
    return p


@pytest.mark.parametrize("guidance_rescale", [0.0, 0.7])
def test_one_window_equals_the_ltx_parent(components, guidance_rescale):
    """A video one window long is plain LTX sampling: the same float32 noise (drawn unpacked, then packed), the
    shifted schedule for the window's sequence length, CFG (with rescale), the window's rotary sizes and frame-rate
    scale, the normalised decode."""
    parent = LTXPipeline(**components)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSLTXLongVideoPipeline(**components)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(
        prompt="a sailboat",
        negative_prompt="blur",
        num_frames=9,
        guidance_scale=3.0,
        guidance_rescale=guidance_rescale,
        frame_rate=25,
        **COMMON,
    )
    expected = parent(**kwargs, generator=_gen(1)).frames
    got = ours(**kwargs, generator=_gen(1), method="multidiffusion", num_candidates=1, window_frames=3).frames
    assert got.shape == expected.shape == (1, 9, 3, 32, 32)
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


@pytest.mark.parametrize("method", ["multidiffusion", "resample", "sequential", "cdgs"])
def test_every_method_makes_a_long_ltx_video(pipe, method):
    out = pipe(
        "a sailboat",
        num_frames=21,
        window_frames=3,
        stride=2,
        method=method,
        num_candidates=2 if method in ("cdgs", "resample", "sequential") else 1,
        generator=_gen(),
        **{**COMMON, "output_type": "latent"},
    )
    assert out.frames.shape == (1, 6, 8, 8, 8)  # (F_latent, C, h, w)
    assert torch.isfinite(out.frames).all()


def test_continuation_keeps_a_clip_and_ltx_refusals_name_the_argument(pipe):
    out = pipe(
        "a sailboat",
        num_frames=21,
        window_frames=3,
        stride=2,
        video=torch.rand(5, 3, 32, 32),
        generator=_gen(),
        **COMMON,
    )
    assert out.frames.shape == (1, 21, 3, 32, 32)
    with pytest.raises(ValueError, match="`prompt_layout` must be 'batch' for LTX-Video"):
        pipe.validate_call(prompt=["a", "b"], prompt_layout="time", num_frames=21, height=32, width=32)
    with pytest.raises(ValueError, match="`decode_noise_scale` must be a number in \\[0, 1\\]"):
        pipe.validate_call(prompt="x", num_frames=21, height=32, width=32, window_frames=3, decode_noise_scale=2.0)
