"""CDGSQwenImagePanoramaPipeline: wide panoramas from Qwen-Image checkpoints by guided search.

Subclasses the living ``QwenImagePipeline`` (Qwen2.5-VL prompt encoding, LoRA loaders, CPU offload, VAE tiling);
``__call__`` is the pipeline's, on the flow panorama body (:class:`~cdgs_gen.pipelines.flow_body.FlowPanoramaMixin`).
What Qwen-Image brings:

* FLUX's layout (2 x 2 latent px per token, the noise drawn unpacked, sizes off the 16-px grid rounded down with the
  parent's warning); each window is packed with window-local ``img_shapes``: a whole image to the model;
* prompts padded with a mask (its ``prompt_embeds_mask``; None where every token counts, as the parent passes it),
  the CFG pair padded to one length so that it batches (the padding is masked: the text positions are unchanged);
* true CFG (``true_cfg_scale > 1`` with a negative prompt) with the parent's rescale of the guided velocity to the
  text branch's norm per token (:meth:`_renormalize_guided`);
* the decode of its one-frame video VAE: ``z * std + mean`` per channel, frame 0 (the flow body's).

Absolute imports only, so the file also loads as a diffusers ``custom_pipeline``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from diffusers import QwenImagePipeline
from diffusers.utils import logging

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning, masked_text_rows
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS, FlowPanoramaMixin
from cdgs_gen.pipelines.panorama_body import CDGSPanoramaPipelineOutput

__all__ = ["CDGSQwenImagePanoramaPipeline", "CDGSPanoramaPipelineOutput", "FLOW_PANORAMA_METHODS"]

logger = logging.get_logger(__name__)


class CDGSQwenImagePanoramaPipeline(FlowPanoramaMixin, QwenImagePipeline):
    r"""Panoramas of any width from a Qwen-Image checkpoint by CDGS.

    Example:
        ```py
        >>> pipe = CDGSQwenImagePanoramaPipeline.from_pretrained("Qwen/Qwen-Image", torch_dtype=torch.bfloat16)
        >>> pipe.enable_model_cpu_offload()
        >>> out = pipe("a mountain range at dusk", negative_prompt=" ", height=1024, width=4096)
        >>> out.images[0].save("pano.png")
        ```
    """

    _latent_multiple = 2  # 2 x 2 latent px packed per token
    _packed_tokens = True
    _linspace_sigmas = True  # the parent's sigmas, dynamically shifted for one window's tokens
    _guidance_scale_optional = True  # for a guidance-distilled checkpoint only, as on the parent
    _batch_prompts_only = "on Qwen-Image: its prompts are token sequences of their own lengths, not interpolated."

    def _renormalize_guided(self, guided: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """The parent's ``comb * |cond| / |comb|``, the norm over each token's channels: each 2 x 2 patch of the
        unpacked window's latent channels."""
        n, c, h, w = guided.shape

        def token_norm(x):
            return torch.linalg.vector_norm(x.view(n, c, h // 2, 2, w // 2, 2), dim=(1, 3, 5), keepdim=True)

        return (guided.view(n, c, h // 2, 2, w // 2, 2) * (token_norm(text) / token_norm(guided))).view_as(guided)

    def _check_as_the_parent_call(self, args) -> None:
        if self.transformer.config.guidance_embeds and args.guidance_scale is None:
            raise ValueError("guidance_scale is required for guidance-distilled model.")

    def _check_cdgs(self, args) -> None:
        scale = args.true_cfg_scale
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not np.isfinite(scale):
            raise ValueError(
                f"`true_cfg_scale` must be a finite number (> 1 with a negative prompt: CFG), got {scale!r}."
            )
        super()._check_cdgs(args)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        negative_prompt: str | list[str] | None = None,
        true_cfg_scale: float = 4.0,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 50,
        guidance_scale: float | None = None,
        num_images_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        prompt_embeds_mask: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds_mask: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        attention_kwargs: dict[str, Any] | None = None,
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
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        image=None,
        image_position: int | str | list | None = None,
        anchor_blend: int = 0,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates Qwen-Image panoramas (around ``image`` when given, as ``CDGSPanoramaPipeline``).

        Arguments are those of ``QwenImagePipeline`` (``sigmas`` is not offered) plus the panorama ones of
        ``CDGSPanoramaPipeline.__call__`` (``method``: every one but ``"syncdiffusion"``). Differences:

        * ``height`` / ``width`` (default the parent's 1024 x 1024: one window) are multiples of 16 px (off that grid
          rounded down with the parent's warning) and ``window_size`` an even number of latent px, default 128
          (1024 px), stride 64;
        * CFG is the parent's true CFG: ``true_cfg_scale > 1`` and a negative prompt (``" "`` will do), each window's
          guided velocity rescaled per token as the parent does; ``inversion_guidance_scale`` defaults to
          ``true_cfg_scale`` under it; ``guidance_scale`` is only for a guidance-distilled checkpoint;
        * ``prompt_layout`` is ``"batch"`` only; ``latents`` are the *unpacked* panorama latent
          `(batch * num_candidates, 16, H / 8, W / 8)`, and so are those a step-end callback sees.

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or ``(images,)`` when
            ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        device = self._execution_device
        has_negative = negative_prompt is not None or negative_prompt_embeds is not None
        if true_cfg_scale > 1 and not has_negative:  # the parent's words
            logger.warning(
                f"true_cfg_scale is passed as {true_cfg_scale}, but classifier-free guidance is not enabled since no "
                "negative_prompt is provided."
            )
        true_cfg = true_cfg_scale > 1 and has_negative
        encode = dict(device=device, num_images_per_prompt=1, max_sequence_length=max_sequence_length)
        given = dict(prompt_embeds=prompt_embeds, prompt_embeds_mask=prompt_embeds_mask)
        texts = [self.encode_prompt(prompt, **given, **encode)]
        if true_cfg:
            negatives = dict(prompt_embeds=negative_prompt_embeds, prompt_embeds_mask=negative_prompt_embeds_mask)
            texts.append(self.encode_prompt(negative_prompt, **negatives, **encode))
        rows = masked_text_rows(*texts)  # the CFG pair padded to one length, so that it batches
        conditioning = RowConditioning(rows[0], rows[1] if true_cfg else None, args.num_candidates)
        guidance = guidance_scale if self.transformer.config.guidance_embeds else None

        def transformer_call(model_in, t, kw):
            n, c, h, w = model_in.shape
            mask = kw["prompt_mask"]
            embedded = None if guidance is None else torch.full((n,), float(guidance), device=model_in.device)
            out = self.transformer(
                hidden_states=self._pack_latents(model_in, n, c, h, w),
                timestep=torch.as_tensor(t, device=model_in.device).expand(n).to(model_in.dtype) / 1000,
                guidance=embedded,
                encoder_hidden_states_mask=None if bool(mask.all()) else mask,  # as the parent passes it
                encoder_hidden_states=kw["prompt_embeds"],
                img_shapes=[[(1, h // 2, w // 2)]] * n,  # window-local positions
                attention_kwargs=self._attention_kwargs,
                return_dict=False,
            )[0]
            f = self.vae_scale_factor
            return self._unpack_latents(out, h * f, w * f, f)[:, :, 0]

        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=transformer_call,
            decode=self._flow_decode,
            latent_dtype=rows[0]["prompt_embeds"].dtype,
            use_cfg=true_cfg,
            cfg_scale=float(true_cfg_scale) if true_cfg else 1.0,
        )
