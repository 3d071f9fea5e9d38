"""CDGSPanoramaXLPipeline: coherent wide panoramas from SDXL checkpoints by guided compositional search.

Subclasses the living ``StableDiffusionXLPipeline`` (two text encoders, pooled embeddings, LoRA loaders, CPU
offload, VAE upcasting); only ``__call__`` is overridden and the panorama body is shared with
:class:`~cdgs_gen.pipelines.pipeline_cdgs_panorama.CDGSPanoramaPipeline` through
:class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaMixin`. Each window gets SDXL's added conditioning (pooled
text embeds and size / crop time ids) for its own size: a window is a whole 1024-px image to the model. Absolute
imports only.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import StableDiffusionXLPipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning
from cdgs_gen.pipelines.panorama_body import SYNC_DEFAULTS, CDGSPanoramaMixin, CDGSPanoramaPipelineOutput

__all__ = ["CDGSPanoramaXLPipeline", "CDGSPanoramaPipelineOutput"]


class CDGSPanoramaXLPipeline(CDGSPanoramaMixin, StableDiffusionXLPipeline):
    r"""Panoramas of any width from an SDXL checkpoint, by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> model = "stabilityai/stable-diffusion-xl-base-1.0"
        >>> pipe = CDGSPanoramaXLPipeline.from_pretrained(model, torch_dtype=torch.float16).to("cuda")
        >>> out = pipe("a photo of a mountain range at twilight", height=1024, width=4096, method="cdgs")
        ```
    """

    _secondary_prompts = ("prompt_2",)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        prompt_2: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 50,
        guidance_scale: float = 5.0,
        negative_prompt: str | list[str] | None = None,
        negative_prompt_2: str | list[str] | None = None,
        num_images_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        pooled_prompt_embeds: torch.Tensor | None = None,
        negative_pooled_prompt_embeds: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        cross_attention_kwargs: dict[str, Any] | None = None,
        guidance_rescale: float = 0.0,
        original_size: tuple[int, int] | None = None,
        crops_coords_top_left: tuple[int, int] = (0, 0),
        target_size: tuple[int, int] | None = None,
        clip_skip: int | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        window_size: int | None = None,
        stride: int | None = None,
        circular_padding: bool = False,
        method: str | None = None,
        num_candidates: int | None = None,
        elite_fraction: float | None = None,
        max_resample: int | None = None,
        exploration_end: float | None = None,
        pruning_end: float | None = None,
        inversion_fraction: float | None = None,
        max_batch_windows: int | None = None,
        return_history: bool | None = None,
        prompt_layout: str = "batch",
        decode_mode: str = "auto",
        sync_weight: float = SYNC_DEFAULTS["sync_weight"],
        sync_decay: float = SYNC_DEFAULTS["sync_decay"],
        sync_steps: int = SYNC_DEFAULTS["sync_steps"],
        sync_lpips: torch.nn.Module | None = None,
        ip_adapter_image=None,
        ip_adapter_image_embeds=None,
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        image=None,
        image_position: int | str | list | None = None,
        anchor_blend: int = 0,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates SDXL panoramas (around ``image`` when given, as ``CDGSPanoramaPipeline``).

        Arguments are those of ``StableDiffusionXLPipeline`` (``denoising_end``, IP adapters and the negative size
        conditioning are not offered) plus the panorama ones of ``CDGSPanoramaPipeline.__call__``. Differences:
        ``height`` / ``width`` default to the parent's (1024 x 1024: one window); the default window is the UNet's
        sample size (128 latent px = 1024 px) and the default stride 16 latent px
        (a 1024x4096 panorama has 25 windows). ``original_size`` / ``target_size`` default to the window's pixel size
        and ``crops_coords_top_left`` to (0, 0): every window is conditioned as a whole, uncropped SDXL image.

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or
            ``(images, nsfw_content_detected)`` when ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        lora_scale = cross_attention_kwargs.get("scale", None) if cross_attention_kwargs is not None else None
        cond, uncond, pooled, uncond_pooled = self.encode_prompt(
            prompt=prompt,
            prompt_2=prompt_2,
            device=self._execution_device,
            num_images_per_prompt=1,
            do_classifier_free_guidance=self.do_classifier_free_guidance,
            negative_prompt=negative_prompt,
            negative_prompt_2=negative_prompt_2,
            prompt_embeds=prompt_embeds,
            negative_prompt_embeds=negative_prompt_embeds,
            pooled_prompt_embeds=pooled_prompt_embeds,
            negative_pooled_prompt_embeds=negative_pooled_prompt_embeds,
            lora_scale=lora_scale,
            clip_skip=self.clip_skip,
        )
        window_px = args.window_size * self.vae_scale_factor
        window_h_px = min(args.height, window_px)
        time_ids = self._get_add_time_ids(
            tuple(original_size or (window_h_px, window_px)),
            tuple(crops_coords_top_left),
            tuple(target_size or (window_h_px, window_px)),
            dtype=cond.dtype,
            text_encoder_projection_dim=int(pooled.shape[-1]),
        ).to(cond.device)
        time_ids = time_ids.expand(cond.shape[0], -1)
        positive = {"prompt_embeds": cond, "text_embeds": pooled, "time_ids": time_ids}
        negative = None
        if self.do_classifier_free_guidance:
            negative = {"prompt_embeds": uncond, "text_embeds": uncond_pooled, "time_ids": time_ids}
        conditioning = RowConditioning(positive, negative, args.num_candidates, placement=self._placement(args))

        def unet_call(model_in, t, kw):
            return self.unet(
                model_in,
                t,
                encoder_hidden_states=kw["prompt_embeds"],
                added_cond_kwargs={"text_embeds": kw["text_embeds"], "time_ids": kw["time_ids"]},
                cross_attention_kwargs=self.cross_attention_kwargs,
                return_dict=False,
            )[0]

        vae_config = self.vae.config
        mean = getattr(vae_config, "latents_mean", None)
        std = getattr(vae_config, "latents_std", None)

        def decode(z):
            z = z.to(self.vae.dtype)
            if mean is not None and std is not None:
                m = torch.tensor(mean).view(1, -1, 1, 1).to(z)
                s = torch.tensor(std).view(1, -1, 1, 1).to(z)
                z = z * s / vae_config.scaling_factor + m
            else:
                z = z / vae_config.scaling_factor
            return self.vae.decode(z, return_dict=False)[0]

        # SDXL's fp16 VAE overflows: decode (and encode an anchor image) in float32 as the parent does, then put it
        # back.
        needs_upcasting = self.vae.dtype == torch.float16 and vae_config.force_upcast
        needs_upcasting = needs_upcasting and (output_type != "latent" or image is not None)
        if needs_upcasting:
            self.vae.to(dtype=torch.float32)
        try:
            return self._generate_panorama(
                args,
                config,
                batch_size,
                conditioning,
                model_call=unet_call,
                decode=decode,
                latent_dtype=cond.dtype,
                callback_names={
                    "prompt_embeds": "prompt_embeds",
                    "negative_prompt_embeds": "prompt_embeds",
                    "add_text_embeds": "text_embeds",
                    "add_time_ids": "time_ids",
                },
            )
        finally:
            if needs_upcasting:
                self.vae.to(dtype=torch.float16)
