"""CDGSPanoramaPipeline: coherent wide panoramas from Stable Diffusion 1.x / 2.x by guided compositional search.

Subclasses the living ``StableDiffusionPipeline`` and inherits its prompt encoding, latent preparation, VAE,
safety checker, LoRA / textual-inversion loaders and CPU offload; only ``check_inputs`` and ``__call__`` are
overridden, and the denoising itself is the domain-agnostic core (:func:`cdgs_gen.guided_search`). Absolute imports
only, so the file also loads as a diffusers ``custom_pipeline``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import PIL.Image
import torch
from diffusers import StableDiffusionPipeline
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback
from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion import rescale_noise_cfg
from diffusers.utils import BaseOutput

from cdgs_gen import (
    CDGSConfig,
    ResamplingScheduler,
    WindowCompositor,
    check_scheduler_supported,
    guided_search,
    plan_windows,
)

PANORAMA_METHODS = ("multidiffusion", "resample", "cdgs")


@dataclass
class CDGSPanoramaPipelineOutput(BaseOutput):
    """Output of the CDGS panorama pipelines.

    Attributes:
        images: `batch_size * num_images_per_prompt` panoramas (PIL, numpy `(N, H, W, 3)` in [0, 1], a `(N, 3, H, W)`
            tensor, or latents), per prompt the best candidate first.
        scores: `(batch_size, num_images_per_prompt)` final curvature scores (lower is better) or None when the
            population was not ranked (one candidate per output).
        nsfw_content_detected: per image, as in ``StableDiffusionPipelineOutput``.
        history: per-step search records (resample count, candidate scores, survivors) when requested.
        window_evaluations: UNet window-evaluations per phase (sample / prune / final); a CFG pair counts once.
    """

    images: list[PIL.Image.Image] | np.ndarray | torch.Tensor
    scores: torch.Tensor | None
    nsfw_content_detected: list[bool] | None
    history: list | None
    window_evaluations: dict[str, int]


class CDGSPanoramaPipeline(StableDiffusionPipeline):
    r"""Panoramas of any width from a Stable Diffusion checkpoint, by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> model = "stabilityai/stable-diffusion-2-base"
        >>> pipe = CDGSPanoramaPipeline.from_pretrained(model, torch_dtype=torch.float16).to("cuda")
        >>> out = pipe("a photo of a mountain range at twilight", height=512, width=4608, method="cdgs")
        >>> out.images[0].save("pano.png")
        ```
    """

    def default_window_size(self) -> int:
        size = self.unet.config.sample_size
        return size if isinstance(size, int) else int(size[-1])

    def check_inputs(
        self,
        prompt,
        height,
        width,
        callback_steps,
        negative_prompt=None,
        prompt_embeds=None,
        negative_prompt_embeds=None,
        ip_adapter_image=None,
        ip_adapter_image_embeds=None,
        callback_on_step_end_tensor_inputs=None,
        window_size: int | None = None,
        stride: int = 8,
        method: str = "cdgs",
        num_candidates: int = 10,
        num_images_per_prompt: int = 1,
        max_batch_windows: int | None = None,
    ):
        """The parent's checks, plus the panorama's: sizes on the latent grid, windows that fit, CDGS knobs."""
        super().check_inputs(
            prompt,
            height,
            width,
            callback_steps,
            negative_prompt,
            prompt_embeds,
            negative_prompt_embeds,
            ip_adapter_image,
            ip_adapter_image_embeds,
            callback_on_step_end_tensor_inputs,
        )
        factor = self.vae_scale_factor
        for name, value in (("height", height), ("width", width)):
            if value % factor:
                raise ValueError(f"`{name}` must be divisible by the VAE scale factor {factor}, got {value}.")
        if method not in PANORAMA_METHODS:
            raise ValueError(f"`method` must be one of {PANORAMA_METHODS}, got {method!r}.")
        window = window_size if window_size is not None else self.default_window_size()
        if not isinstance(window, int) or window < 1:
            raise ValueError(f"`window_size` must be a positive int (latent pixels), got {window_size!r}.")
        latent_width = width // factor
        if window > latent_width:
            raise ValueError(
                f"`window_size` {window} latent px is wider than the panorama ({latent_width} latent px = "
                f"width {width} / {factor}); pass a smaller window_size or a larger width."
            )
        if not isinstance(stride, int) or not 1 <= stride <= window:
            raise ValueError(f"`stride` must be an int in [1, window_size={window}] latent px, got {stride!r}.")
        if not isinstance(num_candidates, int) or num_candidates < 1:
            raise ValueError(f"`num_candidates` must be a positive int, got {num_candidates!r}.")
        if not isinstance(num_images_per_prompt, int) or not 1 <= num_images_per_prompt <= num_candidates:
            raise ValueError(
                f"`num_images_per_prompt` must be in [1, num_candidates={num_candidates}] (the best of the "
                f"population are returned), got {num_images_per_prompt!r}."
            )
        if max_batch_windows is not None and (not isinstance(max_batch_windows, int) or max_batch_windows < 1):
            raise ValueError(f"`max_batch_windows` must be None or a positive int, got {max_batch_windows!r}.")
        check_scheduler_supported(self.scheduler)

    def _window_plans(self, latent_height: int, latent_width: int, window: int, stride: int, circular: bool):
        plans = {3: plan_windows(latent_width, window, stride, circular=circular)}
        if latent_height > window:  # tall panoramas: a grid of windows (never wrapped vertically)
            plans[2] = plan_windows(latent_height, window, stride)
        return plans

    def _decode(self, latents: torch.Tensor, circular: bool, window: int) -> torch.Tensor:
        """VAE decode; with circular padding the latent is wrapped before decoding so the seam is continuous."""
        scale = self.vae.config.scaling_factor
        if not circular:
            return self.vae.decode(latents / scale, return_dict=False)[0]
        pad = min(max(window // 8, 1), latents.shape[-1])
        wrapped = torch.cat([latents[..., -pad:], latents, latents[..., :pad]], dim=-1)
        image = self.vae.decode(wrapped / scale, return_dict=False)[0]
        crop = pad * self.vae_scale_factor
        return image[..., crop:-crop]

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        height: int | None = 512,
        width: int | None = 2048,
        num_inference_steps: int = 50,
        guidance_scale: float = 7.5,
        negative_prompt: str | list[str] | None = None,
        num_images_per_prompt: int = 1,
        eta: float = 0.0,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        cross_attention_kwargs: dict[str, Any] | None = None,
        guidance_rescale: float = 0.0,
        clip_skip: int | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        window_size: int | None = None,
        stride: int = 8,
        circular_padding: bool = False,
        method: str = "cdgs",
        num_candidates: int | None = None,
        elite_fraction: float = 0.4,
        max_resample: int = 10,
        exploration_end: float = 0.2,
        pruning_end: float = 0.5,
        inversion_fraction: float = 0.5,
        max_batch_windows: int | None = None,
        return_history: bool = False,
    ):
        r"""Generates panoramas.

        Args:
            prompt, height, width, num_inference_steps, guidance_scale, negative_prompt, eta, generator,
            prompt_embeds, negative_prompt_embeds, output_type, return_dict, cross_attention_kwargs,
            guidance_rescale, clip_skip, callback_on_step_end, callback_on_step_end_tensor_inputs:
                as in ``StableDiffusionPipeline``. ``width`` may be any multiple of the VAE scale factor at least one
                window wide. ``generator`` is one generator or one per candidate (batch x num_candidates).
            num_images_per_prompt: how many of the population to return per prompt, best first (<= num_candidates).
            latents: `(batch * num_candidates, 4, H/8, W/8)` initial noise.
            window_size: window side in latent px (default: the UNet's sample size, 64 for SD 2 base).
            stride: latent px between windows (default 8 as MultiDiffusion; 16 or 32 cost 2x / 4x fewer UNet
                evaluations per step at some risk of visible seams).
            circular_padding: 360-degree panorama: windows wrap around the width and the decode wraps the seam.
            method: ``"multidiffusion"``, ``"resample"`` or ``"cdgs"``.
            num_candidates: population size B per prompt (default 10 for cdgs, num_images_per_prompt otherwise).
            elite_fraction, max_resample, exploration_end, pruning_end, inversion_fraction: the CDGS knobs with the
                paper's panorama defaults (K = 0.4 B, U_T = 10, k_e = 0.2, k_p = 0.5, P = T/2).
            max_batch_windows: most windows per UNet call (each window is a CFG pair); None = all, halving on OOM.
            return_history: keep the per-step search records in the output.

        Returns:
            :class:`CDGSPanoramaPipelineOutput` (or a tuple ``(images, scores)`` when ``return_dict=False``).
        """
        if isinstance(callback_on_step_end, (PipelineCallback, MultiPipelineCallbacks)):
            callback_on_step_end_tensor_inputs = callback_on_step_end.tensor_inputs
        callback_on_step_end_tensor_inputs = callback_on_step_end_tensor_inputs or ["latents"]
        if num_candidates is None:
            num_candidates = 10 if method == "cdgs" else num_images_per_prompt
        window = window_size if window_size is not None else self.default_window_size()
        self.check_inputs(
            prompt,
            height,
            width,
            None,
            negative_prompt,
            prompt_embeds,
            negative_prompt_embeds,
            None,
            None,
            callback_on_step_end_tensor_inputs,
            window_size=window,
            stride=stride,
            method=method,
            num_candidates=num_candidates,
            num_images_per_prompt=num_images_per_prompt,
            max_batch_windows=max_batch_windows,
        )
        config = CDGSConfig(
            method=method,
            num_candidates=num_candidates,
            elite_fraction=elite_fraction,
            max_resample=max_resample,
            exploration_end=exploration_end,
            pruning_end=pruning_end,
            inversion_fraction=inversion_fraction,
            num_outputs=num_images_per_prompt,
            eta=eta,
            return_history=return_history,
        ).validated()
        if not isinstance(guidance_rescale, (int, float)) or not 0 <= guidance_rescale <= 1:
            raise ValueError(f"`guidance_rescale` must be in [0, 1], got {guidance_rescale!r}.")

        self._guidance_scale = guidance_scale
        self._guidance_rescale = guidance_rescale
        self._clip_skip = clip_skip
        self._cross_attention_kwargs = cross_attention_kwargs
        self._interrupt = False

        if prompt is not None and isinstance(prompt, str):
            batch_size = 1
        elif prompt is not None:
            batch_size = len(prompt)
        else:
            batch_size = prompt_embeds.shape[0]
        device = self._execution_device
        lora_scale = cross_attention_kwargs.get("scale", None) if cross_attention_kwargs is not None else None
        do_cfg = self.do_classifier_free_guidance
        # One embedding per prompt; candidates of a prompt share it (looked up per row by the predictor below).
        cond, uncond = self.encode_prompt(
            prompt,
            device,
            1,
            do_cfg,
            negative_prompt,
            prompt_embeds=prompt_embeds,
            negative_prompt_embeds=negative_prompt_embeds,
            lora_scale=lora_scale,
            clip_skip=self.clip_skip,
        )

        self.scheduler.set_timesteps(num_inference_steps, device=device)
        self._num_timesteps = len(self.scheduler.timesteps)
        population = batch_size * num_candidates
        latents = self.prepare_latents(
            population, self.unet.config.in_channels, height, width, cond.dtype, device, generator, latents
        )
        latent_h, latent_w = latents.shape[-2:]
        compositor = WindowCompositor(
            self._window_plans(latent_h, latent_w, window, stride, circular_padding), max_batch=max_batch_windows
        )

        def predict(windows: torch.Tensor, t: torch.Tensor, rows) -> torch.Tensor:
            # Each row's prompt is its candidate's group; unconditional and conditional branches are paired
            # explicitly, so any batch x num_candidates is guided against its own prompt.
            group = rows.sample_index.to(cond.device) // num_candidates
            if self.do_classifier_free_guidance:
                model_in = torch.cat([windows, windows])
                embeds = torch.cat([uncond[group], cond[group]])
            else:
                model_in, embeds = windows, cond[group]
            out = self.unet(
                model_in,
                t,
                encoder_hidden_states=embeds,
                cross_attention_kwargs=self.cross_attention_kwargs,
                return_dict=False,
            )[0]
            if not self.do_classifier_free_guidance:
                return out
            out_uncond, out_text = out.chunk(2)
            guided = out_uncond + self.guidance_scale * (out_text - out_uncond)
            if self.guidance_rescale > 0.0:
                guided = rescale_noise_cfg(guided, out_text, guidance_rescale=self.guidance_rescale)
            return guided

        def step_callback(i, t, current):
            if callback_on_step_end is None:
                return None
            local = {"latents": current, "prompt_embeds": cond, "negative_prompt_embeds": uncond}
            callback_kwargs = {k: local[k] for k in callback_on_step_end_tensor_inputs}
            outputs = callback_on_step_end(self, i, t, callback_kwargs) or {}
            return outputs.get("latents")

        result = guided_search(
            predict,
            latents,
            ResamplingScheduler(self.scheduler, eta=eta),
            compositor,
            config,
            generator=generator,
            step_callback=step_callback,
            progress_bar=lambda n: self.progress_bar(total=n),
        )

        final = result.latents
        if output_type == "latent":
            image, has_nsfw = final, None
        else:
            image = self._decode(final.to(self.vae.dtype), circular_padding, window)
            image, has_nsfw = self.run_safety_checker(image, device, cond.dtype)
            do_denormalize = [True] * image.shape[0] if has_nsfw is None else [not n for n in has_nsfw]
            image = self.image_processor.postprocess(image, output_type=output_type, do_denormalize=do_denormalize)
        self.maybe_free_model_hooks()
        if not return_dict:
            return image, result.scores
        return CDGSPanoramaPipelineOutput(
            images=image,
            scores=result.scores,
            nsfw_content_detected=has_nsfw,
            history=result.history,
            window_evaluations=dict(result.stats.by_phase),
        )
