"""What the SD and SDXL CDGS panorama pipelines share: argument checks, window plans, the per-row CFG predictor,
per-window prompt placement, the SyncDiffusion baseline and the wide / 360-degree decode.

Kept out of the pipeline classes so each pipeline overrides only ``__call__`` and ``check_inputs`` and nothing is
written twice. Absolute imports only (the pipeline files load as diffusers custom pipelines).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import PIL.Image
import torch
from diffusers.utils import BaseOutput

from cdgs_gen import ResamplingScheduler, WindowCompositor, check_scheduler_supported, guided_search, plan_windows
from cdgs_gen.pipelines.conditioning import (
    RowConditioning,
    callback_tensors,
    make_cfg_predictor,
    read_back_callback,
)

PANORAMA_METHODS = ("multidiffusion", "resample", "cdgs", "spotdiffusion", "sequential", "syncdiffusion")
PROMPT_LAYOUTS = ("batch", "width")
DECODE_MODES = ("auto", "full", "tiled")
# SyncDiffusion's README-recommended settings (REFERENCES.md): w0 = 20, decay 0.95, 10 sync steps, stride 16.
SYNC_DEFAULTS = {"sync_weight": 20.0, "sync_decay": 0.95, "sync_steps": 10}


@dataclass
class CDGSPanoramaPipelineOutput(BaseOutput):
    """Output of the CDGS panorama pipelines.

    Attributes:
        images: `batch_size * num_images_per_prompt` panoramas (PIL images, numpy `(N, H, W, 3)` in [0, 1], a
            `(N, 3, H, W)` tensor in [0, 1], or latents), per prompt the best candidate first.
        scores: `(batch_size, num_images_per_prompt)` final curvature scores (lower is better), or None when the
            population was not ranked (one candidate per output).
        nsfw_content_detected: per image, as in ``StableDiffusionPipelineOutput`` (None without a safety checker).
        history: per-step search records (resample count, candidate scores, survivors) when requested.
        window_evaluations: UNet window-evaluations per phase (sample / prune / final / sync); a CFG pair counts once.
    """

    images: list[PIL.Image.Image] | np.ndarray | torch.Tensor
    scores: torch.Tensor | None
    nsfw_content_detected: list[bool] | None
    history: list | None
    window_evaluations: dict[str, int]


def default_stride(window: int) -> int:
    """Two-fold overlap (stride = window / 2, merge weight 0.5), the paper's composition: at 512x4608 with 64-px
    latent windows that is 17 windows, against MultiDiffusion's 65 at stride 8 (see the README's geometry table)."""
    return max(1, window // 2)


def default_window_size(unet) -> int:
    size = unet.config.sample_size
    return size if isinstance(size, int) else int(size[-1])


def check_panorama_args(
    *,
    vae_scale_factor: int,
    scheduler,
    height: int,
    width: int,
    window_size: int,
    stride: int,
    method: str,
    num_candidates: int,
    num_images_per_prompt: int,
    max_batch_windows: int | None,
    guidance_rescale: float,
    prompt,
    prompt_layout: str,
    decode_mode: str,
    sync_weight: float,
    sync_decay: float,
    sync_steps: int,
) -> None:
    """The checks both panorama pipelines add to their parent's; each error names the argument and what is allowed."""
    for name, value in (("height", height), ("width", width)):
        if not isinstance(value, int) or value <= 0 or value % vae_scale_factor:
            raise ValueError(
                f"`{name}` must be a positive multiple of the VAE scale factor {vae_scale_factor}, got {value!r}."
            )
    if method not in PANORAMA_METHODS:
        raise ValueError(f"`method` must be one of {PANORAMA_METHODS}, got {method!r}.")
    if not isinstance(window_size, int) or window_size < 1:
        raise ValueError(f"`window_size` must be a positive int (latent pixels), got {window_size!r}.")
    latent_width = width // vae_scale_factor
    if window_size > latent_width:
        raise ValueError(
            f"`window_size` {window_size} latent px is wider than the panorama ({latent_width} latent px = "
            f"width {width} / {vae_scale_factor}); pass a smaller window_size or a larger width."
        )
    if not isinstance(stride, int) or not 1 <= stride <= window_size:
        raise ValueError(f"`stride` must be an int in [1, window_size={window_size}] latent px, got {stride!r}.")
    if not isinstance(num_candidates, int) or num_candidates < 1:
        raise ValueError(f"`num_candidates` must be a positive int, got {num_candidates!r}.")
    if not isinstance(num_images_per_prompt, int) or not 1 <= num_images_per_prompt <= num_candidates:
        raise ValueError(
            f"`num_images_per_prompt` must be in [1, num_candidates={num_candidates}] (the best of the population "
            f"are returned), got {num_images_per_prompt!r}."
        )
    if max_batch_windows is not None and (not isinstance(max_batch_windows, int) or max_batch_windows < 1):
        raise ValueError(f"`max_batch_windows` must be None or a positive int, got {max_batch_windows!r}.")
    if not isinstance(guidance_rescale, (int, float)) or not 0 <= guidance_rescale <= 1:
        raise ValueError(f"`guidance_rescale` must be in [0, 1], got {guidance_rescale!r}.")
    if prompt_layout not in PROMPT_LAYOUTS:
        raise ValueError(f"`prompt_layout` must be one of {PROMPT_LAYOUTS}, got {prompt_layout!r}.")
    if prompt_layout == "width" and not (
        isinstance(prompt, (list, tuple)) and len(prompt) >= 1 and all(isinstance(p, str) for p in prompt)
    ):
        raise ValueError(
            "`prompt_layout='width'` places a list of prompts left to right along one panorama; `prompt` must be a "
            f"non-empty list of str, got {prompt!r}."
        )
    if decode_mode not in DECODE_MODES:
        raise ValueError(f"`decode_mode` must be one of {DECODE_MODES}, got {decode_mode!r}.")
    if not isinstance(sync_weight, (int, float)) or sync_weight < 0:
        raise ValueError(f"`sync_weight` must be a number >= 0, got {sync_weight!r}.")
    if not isinstance(sync_decay, (int, float)) or not 0 < sync_decay <= 1:
        raise ValueError(f"`sync_decay` must be in (0, 1], got {sync_decay!r}.")
    if not isinstance(sync_steps, int) or sync_steps < 0:
        raise ValueError(f"`sync_steps` must be an int >= 0, got {sync_steps!r}.")
    check_scheduler_supported(scheduler)


def refuse_ip_adapter(unet, ip_adapter_image, ip_adapter_image_embeds) -> None:
    """IP-Adapter is not offered per window yet: an image (or its embeds) passed, or an adapter loaded into the UNet,
    is a clear error instead of a crash inside the UNet."""
    if ip_adapter_image is not None or ip_adapter_image_embeds is not None:
        raise ValueError(
            "`ip_adapter_image` / `ip_adapter_image_embeds` are not supported by the CDGS panorama pipelines (each "
            "window would need its own image conditioning); pass None."
        )
    if getattr(unet.config, "encoder_hid_dim_type", None) == "ip_image_proj":
        raise ValueError(
            "an IP-Adapter is loaded into the UNet, which the CDGS panorama pipelines do not support; call "
            "`pipe.unload_ip_adapter()` first."
        )


def panorama_compositor(
    latent_height: int, latent_width: int, window: int, stride: int, circular: bool, max_batch: int | None
) -> WindowCompositor:
    """Windows along the width (wrapped when circular); tall panoramas also get windows down the height."""
    plans = {3: plan_windows(latent_width, window, stride, circular=circular)}
    if latent_height > window:
        plans[2] = plan_windows(latent_height, window, stride)
    return WindowCompositor(plans, max_batch=max_batch)


def default_lpips():
    """LPIPS-VGG with its published weights (the linear heads ship with ``lpips``; VGG-16 comes from torchvision)."""
    import lpips

    try:
        return lpips.LPIPS(net="vgg", verbose=False)
    except Exception as error:  # offline: torchvision cannot fetch the VGG-16 backbone
        raise RuntimeError(
            "SyncDiffusion needs LPIPS-VGG, whose VGG-16 backbone torchvision could not load "
            f"({type(error).__name__}: {error}). Put vgg16-397923af.pth (https://download.pytorch.org/models/"
            "vgg16-397923af.pth) in $TORCH_HOME/hub/checkpoints (default ~/.cache/torch/hub/checkpoints), or pass "
            "`sync_lpips=<an LPIPS module>`."
        ) from error


def syncdiffusion_guidance(
    predict,
    compositor: WindowCompositor,
    resampler: ResamplingScheduler,
    decode: Callable,
    lpips_net,
    weight: float,
    decay: float,
    sync_steps: int,
):
    """SyncDiffusion (Lee et al. 2023) as a pre-step latent update for the first ``sync_steps`` steps.

    Each window's Tweedie x0 is decoded; LPIPS to the decoded x0 of its candidate's anchor (middle) window is
    back-propagated through the VAE decoder and the UNet to the window; the windows' gradients are merged by the
    compositor's weighted average (= averaging per-view updated latents, as SyncDiffusion does) and the latent moves
    by ``-weight * decay**i`` times that. The composition step then follows as usual.
    """
    lpips_net = lpips_net.eval()
    for p in lpips_net.parameters():
        p.requires_grad_(False)

    def guidance(i: int, t: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        if i >= sync_steps or weight == 0:
            return latents
        batch = latents.shape[0]
        model_in = resampler.model_input(latents, i).detach()
        windows = compositor.split(model_in)
        rows = compositor.rows(batch, latents.device)
        abar = resampler.abar(i)
        anchor_rows = torch.arange(batch, device=latents.device) * compositor.num_windows + compositor.num_windows // 2
        anchor_rows_sel = rows.select(anchor_rows)
        with torch.no_grad():
            anchor_out = predict(windows[anchor_rows], t, anchor_rows_sel)
            anchor_img = decode(resampler.predict_x0(anchor_out, windows[anchor_rows], abar))
        n = windows.shape[0]
        chunk = n if compositor.max_batch is None else compositor.max_batch
        grads = []
        with torch.enable_grad():
            for s in range(0, n, chunk):
                view = windows[s : s + chunk].detach().requires_grad_(True)
                sel = rows.select(slice(s, s + chunk))
                image = decode(resampler.predict_x0(predict(view, t, sel), view, abar))
                reference = anchor_img[sel.sample_index]
                loss = lpips_net(image.float(), reference.float()).sum()
                grads.append(torch.autograd.grad(loss, view)[0])
        compositor.stats.add(n + batch, -(-n // chunk) + 1, "sync")
        update = compositor.merge(torch.cat(grads), batch)
        return (latents - weight * decay**i * update).to(latents.dtype)

    return guidance


@contextlib.contextmanager
def vae_tiling(vae, enabled: bool):
    """Temporarily switches the VAE's tiled decoding on (restoring the caller's setting afterwards)."""
    before = getattr(vae, "use_tiling", False)
    if enabled and not before:
        vae.enable_tiling()
    try:
        yield
    finally:
        if enabled and not before:
            vae.disable_tiling()


def decode_panorama(
    decode: Callable, vae, latents: torch.Tensor, circular: bool, window: int, decode_mode: str, vae_scale_factor: int
) -> torch.Tensor:
    """Decodes a wide latent without running out of memory; with circular padding the seam is wrapped.

    ``decode_mode="tiled"`` (or ``"auto"`` for latents wider than two windows) uses the VAE's own tiled decode,
    whose tiles are blended over their overlaps. For 360-degree panoramas the latent is padded with its own far
    columns before decoding and the padding cropped after, so the decoder sees the wrap-around neighbourhood.
    """
    tiled = decode_mode == "tiled" or (decode_mode == "auto" and latents.shape[-1] > 2 * window)
    pad = min(max(window // 4, 1), latents.shape[-1]) if circular else 0
    if pad:
        latents = torch.cat([latents[..., -pad:], latents, latents[..., :pad]], dim=-1)
    with vae_tiling(vae, tiled):
        image = decode(latents)
    if pad:
        crop = pad * vae_scale_factor
        image = image[..., crop:-crop]
    return image


def generate_panorama(
    pipe,
    *,
    conditioning: RowConditioning,
    unet_kwargs: Callable[[dict], dict],
    decode: Callable[[torch.Tensor], torch.Tensor],
    batch_size: int,
    latent_dtype: torch.dtype,
    config,
    height: int,
    width: int,
    num_inference_steps: int,
    window: int,
    stride: int,
    circular_padding: bool,
    max_batch_windows: int | None,
    eta: float,
    generator,
    latents: torch.Tensor | None,
    method: str,
    sync: dict,
    callback_on_step_end,
    callback_names: dict[str, str],
    callback_tensor_inputs: list[str],
    decode_mode: str,
    output_type: str,
    return_dict: bool,
):
    """The panorama denoise-and-decode both pipelines run once their prompts are encoded."""
    device = pipe._execution_device
    pipe.scheduler.set_timesteps(num_inference_steps, device=device)
    pipe._num_timesteps = len(pipe.scheduler.timesteps)
    population = batch_size * config.num_candidates
    latents = pipe.prepare_latents(
        population, pipe.unet.config.in_channels, height, width, latent_dtype, device, generator, latents
    )
    compositor = panorama_compositor(
        latents.shape[-2], latents.shape[-1], window, stride, circular_padding, max_batch_windows
    )
    resampler = ResamplingScheduler(pipe.scheduler, eta=eta)

    def unet_call(model_in, t, kwargs):
        return pipe.unet(
            model_in, t, cross_attention_kwargs=pipe.cross_attention_kwargs, return_dict=False, **unet_kwargs(kwargs)
        )[0]

    predict = make_cfg_predictor(pipe, conditioning, unet_call)
    guidance = None
    if method == "syncdiffusion":
        lpips_net = sync["sync_lpips"]
        if lpips_net is None:
            lpips_net = default_lpips()
        elif not isinstance(lpips_net, torch.nn.Module):
            lpips_net = lpips_net()  # a zero-argument factory
        lpips_net = lpips_net.to(device)
        guidance = syncdiffusion_guidance(
            predict,
            compositor,
            resampler,
            decode,
            lpips_net,
            sync["sync_weight"],
            sync["sync_decay"],
            sync["sync_steps"],
        )

    def step_callback(i, t, current):
        if callback_on_step_end is None:
            return None
        local = {"latents": current, **callback_tensors(conditioning, callback_names)}
        outputs = callback_on_step_end(pipe, i, t, {k: local[k] for k in callback_tensor_inputs}) or {}
        read_back_callback(conditioning, callback_names, outputs)
        return outputs.get("latents")

    def progress(total):
        bar = pipe.progress_bar(total=total)
        bar.set_description(f"CDGS {method}")
        return bar

    result = guided_search(
        predict,
        latents,
        resampler,
        compositor,
        config,
        generator=generator,
        step_callback=step_callback,
        progress_bar=progress,
        guidance=guidance,
        interrupt=lambda: bool(getattr(pipe, "_interrupt", False)),
    )
    final = result.latents
    has_nsfw = None
    if output_type == "latent":
        image = final
    else:
        with torch.no_grad():
            image = decode_panorama(
                decode, pipe.vae, final, circular_padding, window, decode_mode, pipe.vae_scale_factor
            )
        if getattr(pipe, "safety_checker", None) is not None:
            image, has_nsfw = pipe.run_safety_checker(image, device, latent_dtype)
        if getattr(pipe, "watermark", None) is not None:  # SDXL's invisible watermark, when installed
            image = pipe.watermark.apply_watermark(image)
        do_denormalize = [True] * image.shape[0] if has_nsfw is None else [not n for n in has_nsfw]
        image = pipe.image_processor.postprocess(image, output_type=output_type, do_denormalize=do_denormalize)
    pipe.maybe_free_model_hooks()
    if not return_dict:  # as the parents: (images, nsfw_content_detected); the scores stay on the output object
        return image, has_nsfw
    return CDGSPanoramaPipelineOutput(
        images=image,
        scores=result.scores,
        nsfw_content_detected=has_nsfw,
        history=result.history,
        window_evaluations=dict(result.stats.by_phase),
    )
