"""The seven CDGS pipelines, each with its diffusers parent, tiny random components and a small call: the registry the
contract tests (``tests/pipelines/test_diffusers_contract.py``, ``test_one_window.py``) run every check on."""

import pytest
import torch
from diffusers import (
    CogVideoXPipeline,
    Flux2KleinPipeline,
    Flux2Pipeline,
    FluxPipeline,
    HunyuanVideo15Pipeline,
    LTXPipeline,
    QwenImagePipeline,
    StableDiffusion3Pipeline,
    StableDiffusionPipeline,
    StableDiffusionXLPipeline,
    WanPipeline,
    ZImagePipeline,
)

from cdgs_gen.pipelines.pipeline_cdgs_flux2_klein_panorama import CDGSFlux2KleinPanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_flux2_panorama import CDGSFlux2PanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_flux_panorama import CDGSFluxPanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_hunyuan_video15_long_video import CDGSHunyuanVideo15LongVideoPipeline
from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
from cdgs_gen.pipelines.pipeline_cdgs_ltx_long_video import CDGSLTXLongVideoPipeline
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_panorama_xl import CDGSPanoramaXLPipeline
from cdgs_gen.pipelines.pipeline_cdgs_qwen_image_panorama import CDGSQwenImagePanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_sd3_panorama import CDGSSD3PanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_wan_long_video import CDGSWanLongVideoPipeline
from cdgs_gen.pipelines.pipeline_cdgs_z_image_panorama import CDGSZImagePanoramaPipeline
from cdgs_gen.testing.tiny_components import (
    tiny_cogvideox_components,
    tiny_flux_components,
    tiny_ltx_components,
    tiny_sd3_components,
    tiny_sd_components,
    tiny_sdxl_components,
    tiny_wan_components,
)
from cdgs_gen.testing.tiny_flux2_components import tiny_flux2_components, tiny_flux2_klein_components
from cdgs_gen.testing.tiny_qwen_components import (
    tiny_hunyuan_video15_components,
    tiny_qwen_image_components,
    tiny_zimage_components,
)


class Kind:
    """How to build one pipeline kind and call it small: ``components(tmp)``, call arguments, its output field and
    its outputs-per-prompt argument."""

    def __init__(
        self, name, cls, parent, components, inputs, output, per_prompt, extra=None, cfg="guidance_scale", slow=False
    ):
        self.name, self.cls, self.parent = name, cls, parent
        self._components, self._inputs = components, inputs
        self.output, self.per_prompt = output, per_prompt
        self.extra = extra or {}
        self.cfg = cfg  # the argument that weighs the CFG pair (Qwen-Image's true_cfg_scale)
        self.slow = slow  # its contract cases run in the slow tier (a parent whose every call is heavy)

    def components(self, tmp_path):
        return self._components(tmp_path)

    def pipe(self, tmp_path, components=None):
        p = self.cls(**(components or self.components(tmp_path)), **self.extra)
        p.set_progress_bar_config(disable=True)
        return p

    def inputs(self, seed=0, **overrides):
        kwargs = {**self._inputs, "generator": torch.Generator().manual_seed(seed)}
        kwargs.update(overrides)
        return kwargs

    @staticmethod
    def returned(pipe, latents):
        """What ``output_type="latent"`` gives for these search latents (FLUX.2's de-normalised VAE latent)."""
        returned = getattr(pipe, "_returned_latents", None)
        return latents if returned is None else returned(latents)

    def images(self, out):
        return getattr(out, self.output)


def _sd(tmp):
    return tiny_sd_components(tmp)


def _sdxl(tmp):
    return tiny_sdxl_components(tmp)


def _video(tmp):
    return tiny_cogvideox_components()


def _flux(tmp):
    return tiny_flux_components(tmp)


def _sd3(tmp):
    return tiny_sd3_components(tmp)


def _wan(tmp):
    return tiny_wan_components()


def _ltx(tmp):
    return tiny_ltx_components()


def _zimage(tmp):
    return tiny_zimage_components()


def _qwenimage(tmp):
    return tiny_qwen_image_components()


def _flux2klein(tmp):
    return tiny_flux2_klein_components()


def _flux2(tmp):
    return tiny_flux2_components()


def _hunyuan15(tmp):
    parts = tiny_hunyuan_video15_components()
    parts["guider"] = parts["guider"].new(guidance_scale=4.0)  # CFG on, as the real checkpoints' guider (6.0)
    return parts


KINDS = {
    "sd": Kind(
        "sd",
        CDGSPanoramaPipeline,
        StableDiffusionPipeline,
        _sd,
        dict(prompt="a canyon", height=64, width=256, num_inference_steps=4, output_type="np"),
        "images",
        "num_images_per_prompt",
    ),
    "sdxl": Kind(
        "sdxl",
        CDGSPanoramaXLPipeline,
        StableDiffusionXLPipeline,
        _sdxl,
        dict(prompt="a canyon", height=128, width=256, num_inference_steps=3, output_type="np"),
        "images",
        "num_images_per_prompt",
        extra={"add_watermarker": False},
    ),
    "video": Kind(
        "video",
        CDGSLongVideoPipeline,
        CogVideoXPipeline,
        _video,
        dict(
            prompt="a fox",
            height=64,
            width=64,
            num_frames=17,
            num_inference_steps=3,
            max_sequence_length=16,
            output_type="np",
        ),
        "frames",
        "num_videos_per_prompt",
    ),
    "flux": Kind(
        "flux",
        CDGSFluxPanoramaPipeline,
        FluxPipeline,
        _flux,
        dict(
            prompt="a canyon",
            height=32,
            width=128,
            window_size=8,
            num_inference_steps=4,
            max_sequence_length=16,
            output_type="np",
        ),
        "images",
        "num_images_per_prompt",
    ),
    "wan": Kind(
        "wan",
        CDGSWanLongVideoPipeline,
        WanPipeline,
        _wan,
        dict(
            prompt="a fox",
            height=16,
            width=16,
            num_frames=17,
            window_frames=3,
            num_inference_steps=3,
            max_sequence_length=16,
            output_type="np",
        ),
        "frames",
        "num_videos_per_prompt",
    ),
    "hunyuan15": Kind(
        "hunyuan15",
        CDGSHunyuanVideo15LongVideoPipeline,
        HunyuanVideo15Pipeline,
        _hunyuan15,
        dict(
            prompt="a fox",
            negative_prompt="blur",
            height=16,
            width=16,
            num_frames=17,  # 9 latent frames (2x temporal): windows of 5
            window_frames=5,  # stride 3
            num_inference_steps=3,
            output_type="np",
        ),
        "frames",
        "num_videos_per_prompt",
        # every model call carries the parent's 729 image-embedding and 1,000 + 256 text tokens: about 0.25 s a row
        slow=True,
    ),
    "ltx": Kind(
        "ltx",
        CDGSLTXLongVideoPipeline,
        LTXPipeline,
        _ltx,
        dict(
            prompt="a sailboat",
            height=32,  # LTXPipeline takes multiples of 32 px
            width=32,
            num_frames=13,
            window_frames=3,
            num_inference_steps=3,
            max_sequence_length=16,
            output_type="np",
        ),
        "frames",
        "num_videos_per_prompt",
    ),
    "sd3": Kind(
        "sd3",
        CDGSSD3PanoramaPipeline,
        StableDiffusion3Pipeline,
        _sd3,
        dict(
            prompt="a canyon",
            height=32,
            width=128,
            window_size=8,
            num_inference_steps=4,
            max_sequence_length=16,
            output_type="np",
        ),
        "images",
        "num_images_per_prompt",
    ),
    "zimage": Kind(
        "zimage",
        CDGSZImagePanoramaPipeline,
        ZImagePipeline,
        _zimage,
        dict(
            prompt="a canyon",
            height=32,
            width=128,
            window_size=8,
            num_inference_steps=4,
            max_sequence_length=32,
            output_type="np",
        ),
        "images",
        "num_images_per_prompt",
    ),
    "qwenimage": Kind(
        "qwenimage",
        CDGSQwenImagePanoramaPipeline,
        QwenImagePipeline,
        _qwenimage,
        dict(
            prompt="a canyon",
            negative_prompt="blurry",
            true_cfg_scale=3.0,  # true CFG, the parent's rescale included
            height=32,
            width=128,
            window_size=8,  # the tiny VAE has 4 px per latent px: 7 windows
            num_inference_steps=4,
            # the parent drops the template's first 34 tokens (the real tokenizer's system prompt) and keeps the next
            # max_sequence_length: the character-level stand-in needs more of them to reach the prompt's own
            max_sequence_length=256,
            output_type="np",
        ),
        "images",
        "num_images_per_prompt",
        cfg="true_cfg_scale",
    ),
    "flux2klein": Kind(
        "flux2klein",
        CDGSFlux2KleinPanoramaPipeline,
        Flux2KleinPipeline,
        _flux2klein,
        dict(
            prompt="a canyon",
            guidance_scale=4.0,  # CFG against the empty prompt, as the base checkpoints run
            height=8,
            width=32,
            window_size=8,  # the tiny VAE has 1 px per latent px: 7 windows
            num_inference_steps=4,
            max_sequence_length=64,
            text_encoder_out_layers=(1,),  # the tiny Qwen3 has 2 layers
            output_type="np",
        ),
        "images",
        "num_images_per_prompt",
    ),
    "flux2": Kind(
        "flux2",
        CDGSFlux2PanoramaPipeline,
        Flux2Pipeline,
        _flux2,
        dict(
            prompt="a canyon",
            guidance_scale=4.0,  # the guidance embedding
            height=8,
            width=32,
            window_size=8,
            num_inference_steps=4,
            # FLUX.2's system message comes first: the character-level stand-in tokenizer needs the parent's default
            # length to reach the prompt
            max_sequence_length=512,
            text_encoder_out_layers=(1,),  # the tiny Mistral has 1 layer
            output_type="np",
        ),
        "images",
        "num_images_per_prompt",
        # every call encodes and attends to 512 text tokens: its contract cases run in the slow tier (the latent
        # layout they would test is [klein]'s, whose cases run in the fast one)
        slow=True,
    ),
}
PANORAMA = ("sd", "sdxl")


def kind_params() -> list:
    """Every kind as a pytest parameter, the heavy ones marked slow (the fast tier stays under its budget)."""
    return [pytest.param(name, marks=pytest.mark.slow) if kind.slow else name for name, kind in KINDS.items()]
