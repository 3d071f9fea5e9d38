"""Loading a pipeline (the hub, a local folder or the bundled demo), choosing its scheduler, and the memory check that
refuses a run that cannot fit."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .errors import CLIError
from .prompts import Item


@dataclass(frozen=True)
class Family:
    """A checkpoint family: the command it serves, its CDGS pipeline, the scheduler built when the shipped one cannot
    be resampled with, and its per-family defaults (size, steps, guidance, frames, fps) for flags left unset."""

    kind: str
    module: str
    cls: str
    fallback_scheduler: str
    defaults: dict = field(default_factory=dict)


_PIPELINES = "cdgs_gen.pipelines."
_SD = Family("panorama", _PIPELINES + "pipeline_cdgs_panorama", "CDGSPanoramaPipeline", "ddim",
             {"height": 512, "width": 4608, "num_inference_steps": 50, "guidance_scale": 7.5})  # fmt: skip
_SDXL = Family("panorama", _PIPELINES + "pipeline_cdgs_panorama_xl", "CDGSPanoramaXLPipeline", "ddim",
               {"height": 1024, "width": 4096, "num_inference_steps": 50, "guidance_scale": 5.0})  # fmt: skip
_FLUX = Family("panorama", _PIPELINES + "pipeline_cdgs_flux_panorama", "CDGSFluxPanoramaPipeline", "flow-euler",
               {"height": 1024, "width": 4096, "num_inference_steps": 28, "guidance_scale": 3.5})  # fmt: skip
_SD3 = Family("panorama", _PIPELINES + "pipeline_cdgs_sd3_panorama", "CDGSSD3PanoramaPipeline", "flow-euler",
              {"height": 1024, "width": 4096, "num_inference_steps": 28, "guidance_scale": 7.0})  # fmt: skip
_COGVIDEOX = Family("video", _PIPELINES + "pipeline_cdgs_long_video", "CDGSLongVideoPipeline", "cogvideox-ddim",
                    {"num_frames": 349, "num_inference_steps": 30, "guidance_scale": 6.0, "fps": 8})  # fmt: skip
_WAN = Family("video", _PIPELINES + "pipeline_cdgs_wan_long_video", "CDGSWanLongVideoPipeline", "unipc",
              {"num_frames": 321, "num_inference_steps": 50, "guidance_scale": 5.0, "fps": 16})  # fmt: skip
_ZIMAGE = Family("panorama", _PIPELINES + "pipeline_cdgs_z_image_panorama", "CDGSZImagePanoramaPipeline", "flow-euler",
                 {"height": 1024, "width": 4096, "num_inference_steps": 50, "guidance_scale": 5.0})  # fmt: skip
_QWEN_IMAGE = Family("panorama", _PIPELINES + "pipeline_cdgs_qwen_image_panorama", "CDGSQwenImagePanoramaPipeline",
                     "flow-euler", {"height": 1024, "width": 4096, "num_inference_steps": 50,
                                    "guidance_scale": None})  # for guidance-distilled checkpoints only  # fmt: skip
_FLUX2_KLEIN = Family("panorama", _PIPELINES + "pipeline_cdgs_flux2_klein_panorama", "CDGSFlux2KleinPanoramaPipeline",
                      "flow-euler", {"height": 1024, "width": 4096, "num_inference_steps": 50,
                                     "guidance_scale": 4.0})  # fmt: skip
_FLUX2 = Family("panorama", _PIPELINES + "pipeline_cdgs_flux2_panorama", "CDGSFlux2PanoramaPipeline", "flow-euler",
                {"height": 1024, "width": 4096, "num_inference_steps": 50, "guidance_scale": 4.0})  # fmt: skip
_HUNYUAN_VIDEO15 = Family("video", _PIPELINES + "pipeline_cdgs_hunyuan_video15_long_video",
                          "CDGSHunyuanVideo15LongVideoPipeline", "flow-euler",
                          {"num_frames": 481, "num_inference_steps": 50, "guidance_scale": None,
                           "fps": 24})  # guidance None: the checkpoint's guider  # fmt: skip

_LTX = Family("video", _PIPELINES + "pipeline_cdgs_ltx_long_video", "CDGSLTXLongVideoPipeline", "flow-euler",
              {"num_frames": 641, "num_inference_steps": 50, "guidance_scale": 3.0, "fps": 25})  # fmt: skip

# model_index.json's _class_name -> the family (the diffusers parents, and the CDGS pipelines saved by this package)
FAMILIES = {
    "StableDiffusionPipeline": _SD,
    "CDGSPanoramaPipeline": _SD,
    "StableDiffusionXLPipeline": _SDXL,
    "CDGSPanoramaXLPipeline": _SDXL,
    "FluxPipeline": _FLUX,
    "CDGSFluxPanoramaPipeline": _FLUX,
    "StableDiffusion3Pipeline": _SD3,
    "CDGSSD3PanoramaPipeline": _SD3,
    "ZImagePipeline": _ZIMAGE,  # Z-Image and Z-Image-Turbo (Turbo: pass --steps 9 --guidance-scale 0, its card's call)
    "CDGSZImagePanoramaPipeline": _ZIMAGE,
    "QwenImagePipeline": _QWEN_IMAGE,  # its true CFG (4.0) runs with a negative prompt: --negative-prompt " "
    "CDGSQwenImagePanoramaPipeline": _QWEN_IMAGE,
    # FLUX.2 [klein]: the base checkpoints' call; the step-distilled ones run --steps 4 --guidance-scale 1
    "Flux2KleinPipeline": _FLUX2_KLEIN,
    "CDGSFlux2KleinPanoramaPipeline": _FLUX2_KLEIN,
    "Flux2Pipeline": _FLUX2,  # FLUX.2 [dev]
    "CDGSFlux2PanoramaPipeline": _FLUX2,
    "CogVideoXPipeline": _COGVIDEOX,
    "CDGSLongVideoPipeline": _COGVIDEOX,
    "HunyuanVideo15Pipeline": _HUNYUAN_VIDEO15,
    "CDGSHunyuanVideo15LongVideoPipeline": _HUNYUAN_VIDEO15,
    "WanPipeline": _WAN,
    "CDGSWanLongVideoPipeline": _WAN,
    "LTXPipeline": _LTX,
    "CDGSLTXLongVideoPipeline": _LTX,
}
DEMO_DEFAULTS = {
    "panorama": {"height": 64, "width": 512, "num_inference_steps": 50, "guidance_scale": 1.0},
    "video": {"num_frames": 49, "num_inference_steps": 30, "guidance_scale": 1.0, "fps": 8},
}


# What the bundled demo models can make: each denoises windows of one fixed size (a Gaussian mixture over exactly
# those values), so a panorama is 64 px high and a video's frames are 64 x 64 px; checked before anything loads.
DEMO_FIXED = {"panorama": {"height": 64}, "video": {"height": 64, "width": 64}}


# the demo models' windows are their native size (a 128-px-wide panorama window, a 13-frame clip): a shorter
# panorama or video has no window they can denoise
DEMO_MIN_FRAMES = 13
DEMO_MINIMUM = {
    "panorama": ("width", 128, "panoramas at least 128 px wide (its window is 128 px)", "a wider panorama"),
    "video": ("num_frames", DEMO_MIN_FRAMES, f"videos of at least {DEMO_MIN_FRAMES} frames (its window is its native "
              "clip)", "more frames"),
}  # fmt: skip


def check_demo_sizes(kind: str, args, lines, prompts: Path) -> None:
    """Refuses, before loading, a flag or a prompt-file line asking the demo model for a size it cannot make."""
    what = "64-px-high panoramas" if kind == "panorama" else "64 x 64 px frames"
    name, least, makes, instead = DEMO_MINIMUM[kind]
    given = [(f"--{name.replace('_', '-')}", getattr(args, name, None))]
    given += [(f"{prompts}:{line.line}: {name!r}", line.overrides.get(name)) for line in lines]
    for where, value in given:
        if isinstance(value, int) and value < least:
            raise CLIError(
                f"{where} {value}: the bundled demo model makes {makes}; ask for {instead} or pass --model."
            )
    for name, allowed in DEMO_FIXED[kind].items():
        flag = getattr(args, name, None)
        if flag is not None and flag != allowed:
            raise CLIError(
                f"--{name} {flag}: the bundled demo model makes {what} only ({name} {allowed}); leave --{name} out "
                "or pass --model."
            )
        for line in lines:
            value = line.overrides.get(name)
            if value is not None and value != allowed:
                raise CLIError(
                    f"{prompts}:{line.line}: {name!r} {value!r}: the bundled demo model makes {what} only ({name} "
                    f"{allowed}); remove {name!r} from that line or pass --model."
                )


def model_family(kind: str, model: str, revision: str | None) -> Family:
    """The family of ``model`` from its ``model_index.json`` (read before any weight); a family this command does not
    serve, or one the package has no pipeline for, is refused in one line naming the supported ones."""
    from diffusers import DiffusionPipeline

    try:
        config = DiffusionPipeline.load_config(model, revision=revision)
    except Exception as error:
        offline = " (offline: HF_HUB_OFFLINE is set)" if os.environ.get("HF_HUB_OFFLINE") else ""
        first = str(error).splitlines()[0] if str(error) else ""
        raise CLIError(f"cannot load model {model!r}{offline}: {type(error).__name__}: {first}") from None
    name = config.get("_class_name", "")
    family = FAMILIES.get(name)
    supported = sorted({k for k, f in FAMILIES.items() if f.kind == kind and not k.startswith("CDGS")})
    if family is None:
        raise CLIError(f"--model {model!r} is a {name or 'pipeline without _class_name'} checkpoint; cdgs-gen {kind} "
                       f"supports: {', '.join(supported)}.")  # fmt: skip
    if family.kind != kind:
        raise CLIError(f"--model {model!r} is a {name} ({family.kind}) checkpoint; `cdgs-gen {kind}` takes: "
                       f"{', '.join(supported)}.")  # fmt: skip
    return family


def load_pipeline(kind: str, model: str | None, dtype: str, revision: str | None, family: Family | None = None):
    """The pipeline (``family``'s CDGS pipeline; the bundled demo without a model), loaded quietly (no per-component
    progress bar, no type warnings for the demo's stand-ins): what the command writes to stderr is its own one-line
    errors."""
    from diffusers.utils import logging as diffusers_logging

    before = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()
    diffusers_logging.disable_progress_bar()
    try:
        return _load_pipeline(kind, model, dtype, revision, family)
    finally:
        diffusers_logging.set_verbosity(before)
        diffusers_logging.enable_progress_bar()


def _load_pipeline(kind: str, model: str | None, dtype: str, revision: str | None, family: Family | None):
    import importlib

    import torch

    torch_dtype = getattr(torch, dtype)
    if model is None:
        from cdgs_gen.synthetic import load_demo_panorama, load_demo_video

        print(f"cdgs-gen: no --model given: using the bundled demo {kind} model (synthetic world, offline).")
        return (load_demo_panorama() if kind == "panorama" else load_demo_video()), "cdgs-gen-demo", None
    family = family or model_family(kind, model, revision)
    try:
        cls = getattr(importlib.import_module(family.module), family.cls)
        pipe = cls.from_pretrained(model, torch_dtype=torch_dtype, revision=revision)
    except Exception as error:
        offline = " (offline: HF_HUB_OFFLINE is set)" if os.environ.get("HF_HUB_OFFLINE") else ""
        first = str(error).splitlines()[0] if str(error) else ""
        raise CLIError(f"cannot load model {model!r}{offline}: {type(error).__name__}: {first}") from None
    return pipe, model, _resolved_revision(pipe, revision)


def choose_scheduler(pipe, kind: str, name: str | None, family: Family | None = None) -> None:
    """``--scheduler NAME`` builds that scheduler from the loaded one's config (a choice that does not fit the model,
    a diffusion scheduler on a flow-matching checkpoint or the reverse, is refused in one line); without it a
    scheduler the search cannot use (the PNDM of SD 1.x / 2.x checkpoints) is converted, as the pipelines themselves
    do."""
    from cdgs_gen.pipelines.call import ensure_supported_scheduler, scheduler_from_config

    if name is not None:
        try:
            pipe.scheduler = scheduler_from_config(name, pipe.scheduler.config)
        except ValueError as error:
            raise CLIError(f"--scheduler: {error}") from None
    else:
        fallback = family.fallback_scheduler if family else ("ddim" if kind == "panorama" else "cogvideox-ddim")
        ensure_supported_scheduler(pipe, fallback)


def _resolved_revision(pipe, revision):
    path = str(getattr(pipe.config, "_name_or_path", "") or "")
    parts = Path(path).parts
    if "snapshots" in parts:  # a hub cache path: .../snapshots/<commit>
        return parts[parts.index("snapshots") + 1]
    return revision


# Bytes per latent value the search keeps per candidate (float32 noise, clean, current and model output latents, the
# callback's canvas, a refill draw) and per decoded value (the float32 image, its uint8 copy, the saved file's buffer).
SEARCH_COPIES, DECODE_BYTES = 6 * 4, 4 + 1 + 1


def memory_needed(pipe, kind: str, kw: dict) -> dict[str, int]:
    """Bytes one item needs, estimated before any work: the search's latents (every candidate) and the decoded output
    (one at a time). A model's own activations are not counted: they depend on the window, not on the length."""
    if kind == "panorama":
        factor, channels = pipe.vae_scale_factor, pipe._latent_channels()
        latent = channels * (kw["height"] // factor) * (kw["width"] // factor)
        decoded = 3 * kw["height"] * kw["width"]
    else:
        spatial, temporal = pipe.vae_scale_factor_spatial, pipe.vae_scale_factor_temporal
        channels = pipe._latent_channels()
        default_height, default_width = pipe._default_size()
        height = kw.get("height") or default_height
        width = kw.get("width") or default_width
        frames = (kw["num_frames"] - 1) // temporal + 1
        latent = channels * frames * (height // spatial) * (width // spatial)
        decoded = 3 * kw["num_frames"] * height * width
    return {"latents": latent * kw["num_candidates"] * SEARCH_COPIES, "decoded": decoded * DECODE_BYTES}


def available_memory(device: str | None) -> tuple[int | None, str]:
    """Free bytes where the latents live (a CUDA device's free memory, else this machine's available memory)."""
    import torch

    if device is not None and device.startswith("cuda") and torch.cuda.is_available():
        return int(torch.cuda.mem_get_info(torch.device(device))[0]), f"free on {device}"
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "available on this machine"
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "available on this machine"
    except (ValueError, OSError, AttributeError):
        return None, ""


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_memory(pipe, kind: str, item: Item, kw: dict, device: str | None, streamed: bool = False) -> None:
    """Refuses, in one line with the figures, an item whose latents or decoded output cannot fit (a streamed video is
    decoded chunk by chunk: only its latents count)."""
    need = memory_needed(pipe, kind, kw)
    if streamed:
        need["decoded"] = 0
    free, where = available_memory(device)
    host, host_where = available_memory("cpu")
    size = f"{kw['width']} x {kw['height']} px" if kind == "panorama" else f"{kw['num_frames']} frames"
    for part, limit, place in (("latents", free, where), ("decoded", host, host_where)):
        if limit is not None and need[part] > limit:
            what = (
                f"its search latents need about {_gib(need[part])} ({kw['num_candidates']} candidates)"
                if part == "latents"
                else f"its decoded output needs about {_gib(need[part])}"
            )
            raise CLIError(
                f"item {item.id}: a {size} {kind} does not fit: {what}, {_gib(limit)} {place}. Make it smaller "
                f"(--width / --height / --num-frames) or use fewer --num-candidates."
            )


def check_device(device: str | None) -> None:
    """A device the machine has, checked before the model loads."""
    if device is None:
        return
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise CLIError(f"--device must be a torch device such as cpu, cuda or cuda:1, got {device!r}.") from None
    if parsed.type == "cpu":
        return
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (parsed.index is not None and parsed.index >= count):
            raise CLIError(f"--device {device!r} is not available here ({count} CUDA device(s)).")
        return
    backend = getattr(torch, parsed.type, None) or getattr(torch.backends, parsed.type, None)
    if backend is None or not getattr(backend, "is_available", lambda: False)():
        raise CLIError(f"--device {device!r} is not available here.")
