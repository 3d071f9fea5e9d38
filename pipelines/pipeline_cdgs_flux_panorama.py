"""CDGSFluxPanoramaPipeline: coherent wide panoramas from FLUX.1 checkpoints by guided compositional search.

Subclasses the living ``FluxPipeline`` (CLIP + T5 prompt encoding, LoRA loaders, CPU offload, VAE slicing / tiling);
only ``__call__`` is overridden (``check_inputs`` is the body's: the parent's, then the CDGS checks) and the panorama
body is the flow-matching one (:class:`~cdgs_gen.pipelines.flow_body.FlowPanoramaMixin`). What FLUX brings:

* the core composes the *unpacked* latent `(B, 16, H / 8, W / 8)`; each window is packed into FLUX's 2 x 2-patch
  tokens for its model call with window-local ``img_ids``, so every window is a whole image to the model;
* FluxPipeline's sigmas ``linspace(1, 1 / T, T)``, shifted for one *window's* sequence length (the model's);
* FLUX.1-dev's distilled guidance is the ``guidance`` embedding (``guidance_scale``, no CFG batch); schnell has none;
  ``true_cfg_scale > 1`` with a ``negative_prompt`` runs true classifier-free guidance, as the parent does;
* the decode is FLUX's ``z / scaling_factor + shift_factor``.

Absolute imports only, so the file also loads as a diffusers ``custom_pipeline``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from diffusers import FluxPipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS, FlowPanoramaMixin
from cdgs_gen.pipelines.panorama_body import CDGSPanoramaPipelineOutput

__all__ = ["CDGSFluxPanoramaPipeline", "CDGSPanoramaPipelineOutput", "FLOW_PANORAMA_METHODS"]


class CDGSFluxPanoramaPipeline(FlowPanoramaMixin, FluxPipeline):
    r"""Panoramas of any width from a FLUX.1 checkpoint (dev or schnell) by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> pipe = CDGSFluxPanoramaPipeline.from_pretrained("black-forest-labs/FLUX.1-dev", torch_dtype=torch.bfloat16)
        >>> pipe.enable_model_cpu_offload()
        >>> out = pipe("a photo of a mountain range at twilight", height=1024, width=4096, method="cdgs")
        >>> out.images[0].save("pano.png")
        ```
    """

    _latent_multiple = 2  # 2 x 2 latent pixels packed per token
    _packed_tokens = True
    _linspace_sigmas = True  # FluxPipeline's sigmas
    _secondary_prompts = ("prompt_2",)

    def _check_as_the_parent_call(self, args) -> None:
        """FluxPipeline's ``__call__`` refuses true CFG on prompt and negative embeds of different shapes."""
        negative = args.negative_prompt is not None or (
            args.negative_prompt_embeds is not None and args.negative_pooled_prompt_embeds is not None
        )
        scale = args.true_cfg_scale
        true_cfg = isinstance(scale, (int, float)) and scale > 1 and negative
        embeds, negative_embeds = args.prompt_embeds, args.negative_prompt_embeds
        if true_cfg and embeds is not None and negative_embeds is not None and embeds.shape != negative_embeds.shape:
            raise ValueError(
                "`prompt_embeds` and `negative_prompt_embeds` must have the same shape when passed directly, but got: "
                f"`prompt_embeds` {tuple(embeds.shape)} != `negative_prompt_embeds` {tuple(negative_embeds.shape)}."
            )

    def _check_cdgs(self, args) -> None:
        scale = args.true_cfg_scale
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not np.isfinite(scale) or scale < 1:
            raise ValueError(f"`true_cfg_scale` must be a finite number >= 1, got {scale!r}.")
        super()._check_cdgs(args)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        prompt_2: str | list[str] | None = None,
        negative_prompt: str | list[str] | None = None,
        negative_prompt_2: str | list[str] | None = None,
        true_cfg_scale: float = 1.0,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 28,
        guidance_scale: float = 3.5,
        num_images_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        pooled_prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        negative_pooled_prompt_embeds: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        joint_attention_kwargs: dict[str, Any] | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        max_sequence_length: int = 512,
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
        ip_adapter_image=None,
        ip_adapter_image_embeds=None,
        negative_ip_adapter_image=None,
        negative_ip_adapter_image_embeds=None,
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        image=None,
        image_position: int | str | list | None = None,
        anchor_blend: int = 0,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates FLUX panoramas (around ``image`` when given, as ``CDGSPanoramaPipeline``).

        Arguments are those of ``FluxPipeline`` (``sigmas`` and the IP adapters are not offered) plus the panorama
        ones of ``CDGSPanoramaPipeline.__call__`` (``method``: every one but ``"syncdiffusion"``). Differences:

        * ``height`` / ``width`` (default the parent's 1024 x 1024: one window) are multiples of 16 px (a token is
          2 x 2 latent px; off that grid they are rounded down with the parent's warning) and ``window_size`` an even
          number of latent px, default 128 (1024 px, FLUX's own size), stride 64; a 1024x4096 panorama has 7 windows;
        * ``guidance_scale`` is FLUX.1-dev's guidance embedding (ignored by schnell, which has none); true CFG
          (``negative_prompt`` and ``true_cfg_scale > 1``) doubles the model calls, as in the parent;
        * ``latents`` and the latents a step-end callback sees are the *unpacked* panorama latent
          `(batch * num_candidates, 16, H / 8, W / 8)` (a panorama has no one token sequence);
        * ``inversion_guidance_scale`` defaults to ``true_cfg_scale`` under true CFG (the scale of the CFG pair the
          scores are measured with), else it has nothing to set (the guidance embedding is the sampler's).

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or ``(images,)`` as the parent.
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        device = self._execution_device
        has_negative = negative_prompt is not None or (
            negative_prompt_embeds is not None and negative_pooled_prompt_embeds is not None
        )
        true_cfg = true_cfg_scale > 1 and has_negative
        lora_scale = (joint_attention_kwargs or {}).get("scale", None)
        encode = dict(device=device, num_images_per_prompt=1, max_sequence_length=max_sequence_length)
        encode.update(lora_scale=lora_scale)
        cond, pooled, text_ids = self.encode_prompt(
            prompt, prompt_2, prompt_embeds=prompt_embeds, pooled_prompt_embeds=pooled_prompt_embeds, **encode
        )
        positive, negative = {"prompt_embeds": cond, "pooled_projections": pooled}, None
        if true_cfg:
            uncond, uncond_pooled, _ = self.encode_prompt(
                negative_prompt,
                negative_prompt_2,
                prompt_embeds=negative_prompt_embeds,
                pooled_prompt_embeds=negative_pooled_prompt_embeds,
                **encode,
            )
            negative = {"prompt_embeds": uncond, "pooled_projections": uncond_pooled}
        conditioning = RowConditioning(positive, negative, args.num_candidates, placement=self._placement(args))
        embeds_guidance = bool(self.transformer.config.guidance_embeds)

        def transformer_call(model_in, t, kw):
            n, c, h, w = model_in.shape
            packed = self._pack_latents(model_in, n, c, h, w)
            # window-local positions: the window is a whole image to the model
            img_ids = self._prepare_latent_image_ids(n, h // 2, w // 2, model_in.device, model_in.dtype)
            guidance = None
            if embeds_guidance:
                guidance = torch.full((n,), float(self._guidance_scale), device=model_in.device, dtype=torch.float32)
            timestep = torch.as_tensor(t, device=model_in.device).expand(n).to(model_in.dtype)
            out = self.transformer(
                hidden_states=packed,
                timestep=timestep / 1000,
                guidance=guidance,
                pooled_projections=kw["pooled_projections"],
                encoder_hidden_states=kw["prompt_embeds"],
                txt_ids=text_ids,
                img_ids=img_ids,
                joint_attention_kwargs=self.joint_attention_kwargs,
                return_dict=False,
            )[0]
            f = self.vae_scale_factor
            return self._unpack_latents(out, h * f, w * f, f)

        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=transformer_call,
            decode=self._flow_decode,
            latent_dtype=cond.dtype,
            use_cfg=true_cfg,
            cfg_scale=float(true_cfg_scale) if true_cfg else None,
        )
