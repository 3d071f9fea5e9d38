"""Test and demo fixtures, kept apart from the library as diffusers keeps ``testing_utils``.

- :mod:`cdgs_gen.testing.tiny_components`: tiny random-weight Stable Diffusion, SDXL and CogVideoX components built
  from configs in-process, with locally built tokenizers (tests, examples and the cost benchmarks run on them).
- :func:`load_checkpoint_config`: the shipped config.json values of the real checkpoints users load
  (``testing/checkpoints/<name>.json``), to build the real architectures with random weights or on the meta
  device; :func:`meta_pipeline` builds a flow family's CDGS pipeline (FLUX.1, FLUX.2, SD3.5, Z-Image,
  Qwen-Image, Wan, LTX-Video, HunyuanVideo 1.5) from one, on the meta device, and :func:`checkpoint_pipeline` the
  same with random weights on any device.
It sits on the pipelines (it builds diffusers and transformers models); the synthetic layer's demo models use its
tokenizers and schedulers, and nothing in the core imports it.
"""

from __future__ import annotations

import json
from pathlib import Path

CHECKPOINTS = Path(__file__).parent / "checkpoints"


def checkpoint_names() -> list[str]:
    """The real checkpoints whose configs ship here (``sd15``, ``sd2_base``, ``cogvideox_2b``, ...)."""
    return sorted(p.stem for p in CHECKPOINTS.glob("*.json"))


def load_checkpoint_config(name: str) -> dict:
    """The shipped config.json values of a real checkpoint: its scheduler, UNet or transformer and VAE, as the hub has
    them."""
    path = CHECKPOINTS / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"`name` must be one of {checkpoint_names()}, got {name!r}.")
    return json.loads(path.read_text())


# the flow-matching families' fixtures -> the CDGS pipeline each loads into (module, class)
FLOW_PIPELINES = {
    "flux": ("cdgs_gen.pipelines.pipeline_cdgs_flux_panorama", "CDGSFluxPanoramaPipeline"),
    "sd3": ("cdgs_gen.pipelines.pipeline_cdgs_sd3_panorama", "CDGSSD3PanoramaPipeline"),
    "wan": ("cdgs_gen.pipelines.pipeline_cdgs_wan_long_video", "CDGSWanLongVideoPipeline"),
    "ltx": ("cdgs_gen.pipelines.pipeline_cdgs_ltx_long_video", "CDGSLTXLongVideoPipeline"),
    "zimage": ("cdgs_gen.pipelines.pipeline_cdgs_z_image_panorama", "CDGSZImagePanoramaPipeline"),
    "qwenimage": ("cdgs_gen.pipelines.pipeline_cdgs_qwen_image_panorama", "CDGSQwenImagePanoramaPipeline"),
    "flux2klein": ("cdgs_gen.pipelines.pipeline_cdgs_flux2_klein_panorama", "CDGSFlux2KleinPanoramaPipeline"),
    "flux2": ("cdgs_gen.pipelines.pipeline_cdgs_flux2_panorama", "CDGSFlux2PanoramaPipeline"),
    "hunyuan15": (
        "cdgs_gen.pipelines.pipeline_cdgs_hunyuan_video15_long_video",
        "CDGSHunyuanVideo15LongVideoPipeline",
    ),
}
# the UNet / CogVideoX checkpoints -> their CDGS pipeline (checkpoint_pipeline builds them too: plans and counts)
DENOISER_PIPELINES = {
    "panorama": ("cdgs_gen.pipelines.pipeline_cdgs_panorama", "CDGSPanoramaPipeline"),
    "panorama_xl": ("cdgs_gen.pipelines.pipeline_cdgs_panorama_xl", "CDGSPanoramaXLPipeline"),
    "video": ("cdgs_gen.pipelines.pipeline_cdgs_long_video", "CDGSLongVideoPipeline"),
}


def _build(config: dict, device: str | None, overrides: dict | None = None):
    """One diffusers model from its shipped config: on the meta device (no memory, no weights), or built with
    diffusers' own random initialisation straight on ``device`` (None: the default device)."""
    import diffusers
    import torch

    config = {**config, **(overrides or {})}
    cls = getattr(diffusers, config.pop("_class_name"))
    if device is None:
        return cls.from_config(config)
    with torch.device(device):
        return cls.from_config(config)


def checkpoint_pipeline(name: str, device: str = "meta", transformer_overrides: dict | None = None):
    """A flow-family checkpoint's CDGS pipeline with its real transformer(s) and VAE and its real scheduler; no text
    encoders (calls pass ``prompt_embeds``). ``device="meta"``: no memory, no weights, for plans, checks and
    parameter counts at the real sizes; any other device: random weights (diffusers' initialisation) built there,
    for timing the real architecture (``eval/benchmarks/gpu_bench.py``). ``transformer_overrides`` replace config
    fields (``{"num_layers": 1}`` for a quick run of the script on a CPU)."""
    import importlib

    ck = load_checkpoint_config(name)
    known = {**FLOW_PIPELINES, **DENOISER_PIPELINES}
    if ck["pipeline"] not in known:
        raise ValueError(
            f"`name` {name!r} is a {ck['pipeline']!r} checkpoint; checkpoint_pipeline builds {tuple(known)}."
        )
    module, cls_name = known[ck["pipeline"]]
    cls = getattr(importlib.import_module(module), cls_name)
    denoiser = "unet" if "unet" in ck else "transformer"
    parts = {
        "scheduler": _build(ck["scheduler"], device=None),
        "vae": _build(ck["vae"], device=device),
        denoiser: _build(ck[denoiser], device=device, overrides=transformer_overrides),
    }
    if ck["pipeline"] in ("panorama", "panorama_xl"):
        from cdgs_gen.pipelines.call import scheduler_from_config

        parts["scheduler"] = scheduler_from_config("ddim", ck["scheduler"])  # as the pipeline swaps the shipped one
        encoders = {"text_encoder": None, "tokenizer": None, "image_encoder": None, "feature_extractor": None}
        if ck["pipeline"] == "panorama":
            return cls(**parts, **encoders, safety_checker=None, requires_safety_checker=False)
        return cls(**parts, **encoders, text_encoder_2=None, tokenizer_2=None)
    if ck["pipeline"] == "video":
        return cls(**parts, text_encoder=None, tokenizer=None)
    if ck["pipeline"] == "wan":
        transformer_2 = (
            _build(ck["transformer_2"], device=device, overrides=transformer_overrides)
            if "transformer_2" in ck
            else None
        )
        return cls(**parts, transformer_2=transformer_2, text_encoder=None, tokenizer=None, **ck["pipeline_config"])
    if ck["pipeline"] in ("ltx", "zimage", "qwenimage", "flux2"):
        return cls(**parts, text_encoder=None, tokenizer=None)
    if ck["pipeline"] == "hunyuan15":
        encoders = {"text_encoder": None, "tokenizer": None, "text_encoder_2": None, "tokenizer_2": None}
        return cls(**parts, **encoders, guider=_build(ck["guider"], device=None))
    if ck["pipeline"] == "flux2klein":
        return cls(**parts, text_encoder=None, tokenizer=None, **ck["pipeline_config"])
    encoders = {"text_encoder": None, "tokenizer": None, "text_encoder_2": None, "tokenizer_2": None}
    if ck["pipeline"] == "sd3":
        encoders.update(text_encoder_3=None, tokenizer_3=None)
    return cls(**parts, **encoders)


def meta_pipeline(name: str):
    """A checkpoint's CDGS pipeline with its real transformer(s) and VAE on the meta device (no memory, no
    weights) and its real scheduler; no text encoders. For plans, checks and parameter counts at the real sizes
    (``validate_call`` runs every check a call would)."""
    return checkpoint_pipeline(name, device="meta")


__all__ = [
    "CHECKPOINTS",
    "FLOW_PIPELINES",
    "checkpoint_names",
    "checkpoint_pipeline",
    "load_checkpoint_config",
    "meta_pipeline",
]
