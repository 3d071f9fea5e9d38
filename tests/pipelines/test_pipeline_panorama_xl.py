import pytest
import torch
from diffusers import StableDiffusionXLPipeline

from cdgs_gen.pipelines.pipeline_cdgs_panorama_xl import CDGSPanoramaXLPipeline
from cdgs_gen.testing.tiny_components import tiny_sdxl_components

# tiny SDXL: 16 latent px windows (128 px), VAE factor 8


@pytest.fixture(scope="module")
def components(tmp_path_factory):
    return tiny_sdxl_components(tmp_path_factory.mktemp("tiny_sdxl"))


@pytest.fixture
def pipe(components):
    p = CDGSPanoramaXLPipeline(**components, add_watermarker=False)
    p.set_progress_bar_config(disable=True)
    return p


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_one_window_equals_the_sdxl_parent(components):
    """With the panorama exactly one window wide, multidiffusion is plain SDXL sampling: same added conditioning,
    same CFG, same scheduler steps."""
    parent = StableDiffusionXLPipeline(**components, add_watermarker=False)
    parent.set_progress_bar_config(disable=True)
    ours = CDGSPanoramaXLPipeline(**components, add_watermarker=False)
    ours.set_progress_bar_config(disable=True)
    kwargs = dict(
        prompt="a lighthouse", height=128, width=128, num_inference_steps=4, guidance_scale=5.0, output_type="latent"
    )
    expected = parent(**kwargs, generator=_gen(2)).images
    got = ours(**kwargs, generator=_gen(2), method="multidiffusion", num_candidates=1).images
    assert torch.allclose(got, expected, atol=1e-5), (got - expected).abs().max()


@pytest.mark.parametrize("method", ["multidiffusion", "resample", "cdgs"])
def test_wide_sdxl_panorama_runs_every_method(pipe, method):
    out = pipe(
        "a harbour",
        height=128,
        width=512,
        num_inference_steps=3,
        output_type="latent",
        method=method,
        num_candidates=3,
        num_images_per_prompt=2,
        stride=8,
        generator=_gen(),
        **({} if method == "multidiffusion" else {"max_resample": 2}),  # multidiffusion refuses it: no effect
    )
    assert out.images.shape == (2, 4, 16, 64)  # 7 overlapping windows
    assert out.scores.shape == (1, 2) and (out.scores[:, 1:] >= out.scores[:, :-1]).all()


def test_sdxl_cfg_pairs_each_prompt(pipe):
    common = dict(
        height=128,
        width=256,
        num_inference_steps=2,
        output_type="latent",
        method="multidiffusion",
        num_candidates=1,
        stride=8,
    )
    both = pipe(["a red sky", "a green field"], generator=[_gen(0), _gen(1)], **common).images
    for k, prompt in enumerate(["a red sky", "a green field"]):
        alone = pipe(prompt, generator=_gen(k), **common).images
        assert torch.allclose(both[k : k + 1], alone, atol=1e-5)


def test_sdxl_pil_output_and_circular(pipe):
    out = pipe(
        "a desert",
        height=128,
        width=256,
        num_inference_steps=2,
        method="multidiffusion",
        num_candidates=1,
        circular_padding=True,
        stride=8,
        generator=_gen(),
    )
    assert out.images[0].size == (256, 128)


def test_sdxl_bad_inputs(pipe):
    with pytest.raises(ValueError, match="wider than the panorama"):
        pipe("a sea", height=128, width=64, window_size=16, num_inference_steps=2)
    with pytest.raises(ValueError, match="num_images_per_prompt"):
        pipe("a sea", height=128, width=256, num_candidates=1, num_images_per_prompt=2)


def test_sdxl_loads_as_a_custom_pipeline(pipe, tmp_path):
    from pathlib import Path

    from diffusers import DiffusionPipeline

    pipe.save_pretrained(tmp_path / "saved")
    file = Path(__file__).resolve().parents[2] / "pipelines" / "pipeline_cdgs_panorama_xl.py"
    loaded = DiffusionPipeline.from_pretrained(tmp_path / "saved", custom_pipeline=str(file), trust_remote_code=True)
    assert type(loaded).__name__ == "CDGSPanoramaXLPipeline"


def _record_unet_batches(pipe):
    sizes = []
    forward = pipe.unet.forward

    def recording(sample, *args, **kwargs):
        sizes.append(sample.shape[0])
        return forward(sample, *args, **kwargs)

    pipe.unet.forward = recording
    return sizes


def test_diffusers_cfg_cutoff_callback_gets_every_tensor_and_turns_guidance_off(pipe):
    """diffusers' own SDXLCFGCutoffCallback reads prompt_embeds / add_text_embeds / add_time_ids (CFG-concatenated),
    keeps the conditional rows and sets the guidance scale to 0: from its step on, the UNet sees no unconditional
    branch."""
    from diffusers.callbacks import SDXLCFGCutoffCallback

    sizes = _record_unet_batches(pipe)
    kwargs = dict(height=128, width=256, num_inference_steps=4, guidance_scale=5.0, output_type="latent")
    out = pipe(
        "a harbour",
        **kwargs,
        method="multidiffusion",
        num_candidates=1,
        generator=_gen(),
        callback_on_step_end=SDXLCFGCutoffCallback(cutoff_step_ratio=None, cutoff_step_index=1),
    )
    windows = 3  # 256 px = 32 latent px, windows of 16 at stride 8
    assert sizes == [2 * windows, 2 * windows, windows, windows]  # steps 0-1 guided (the cutoff acts after step 1)
    plain = pipe("a harbour", **kwargs, method="multidiffusion", num_candidates=1, generator=_gen()).images
    assert not torch.allclose(out.images, plain)


def test_callback_tensors_are_read_back(pipe):
    """A callback that zeroes the pooled text embeddings changes what the UNet is given afterwards."""
    seen = {}

    def zero_pooled(p, i, t, tensors):
        seen[i] = sorted(tensors)
        return {"add_text_embeds": torch.zeros_like(tensors["add_text_embeds"])}

    kwargs = dict(height=128, width=256, num_inference_steps=3, guidance_scale=5.0, output_type="latent")
    changed = pipe(
        "a harbour",
        **kwargs,
        method="multidiffusion",
        num_candidates=1,
        generator=_gen(),
        callback_on_step_end=zero_pooled,
        callback_on_step_end_tensor_inputs=["latents", "add_text_embeds"],
    )
    plain = pipe("a harbour", **kwargs, method="multidiffusion", num_candidates=1, generator=_gen())
    assert seen[0] == ["add_text_embeds", "latents"]
    assert not torch.allclose(changed.images, plain.images)
