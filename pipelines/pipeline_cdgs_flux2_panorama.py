"""CDGSFlux2PanoramaPipeline: wide panoramas from FLUX.2 [dev] by guided search.

Subclasses the living ``Flux2Pipeline`` (Mistral Small 3 prompt encoding and its caption upsampling, LoRA loaders,
CPU offload); ``__call__`` is the pipeline's. The latent layout is FLUX.2's, shared with
[klein] (:class:`~cdgs_gen.pipelines.flux2_body.Flux2PanoramaMixin`); what [dev] adds is its guidance embedding
(``guidance_scale``, no CFG batch) and its text encoder.

Absolute imports only, so the file also loads as a diffusers ``custom_pipeline``.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import Flux2Pipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS
from cdgs_gen.pipelines.flux2_body import Flux2PanoramaMixin
from cdgs_gen.pipelines.panorama_body import CDGSPanoramaPipelineOutput

__all__ = ["CDGSFlux2PanoramaPipeline", "CDGSPanoramaPipelineOutput", "FLOW_PANORAMA_METHODS"]


class CDGSFlux2PanoramaPipeline(Flux2PanoramaMixin, Flux2Pipeline):
    r"""Panoramas of any width from FLUX.2 [dev] by CDGS.

    Example:
        ```py
        >>> pipe = CDGSFlux2PanoramaPipeline.from_pretrained(
        ...     "black-forest-labs/FLUX.2-dev", torch_dtype=torch.bfloat16
        ... )
        >>> pipe.enable_model_cpu_offload()
        >>> out = pipe(prompt="a mountain range at dusk", height=1024, width=4096)
        >>> out.images[0].save("pano.png")
        ```
    """

    @torch.no_grad()
    def __call__(
        self,
        image=None,
        prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 50,
        guidance_scale: float = 4.0,
        num_images_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        attention_kwargs: dict[str, Any] | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        max_sequence_length: int = 512,
        text_encoder_out_layers: tuple[int, ...] = (10, 20, 30),
        caption_upsample_temperature: float | None = None,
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
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates FLUX.2 [dev] panoramas.

        Arguments are those of ``Flux2Pipeline`` (``sigmas`` is not offered; ``image``, the parent's reference images,
        is refused) plus the panorama ones of ``CDGSPanoramaPipeline.__call__`` (``method``: every one but
        ``"syncdiffusion"``; no ``image_position``). Differences:

        * ``height`` / ``width`` (default the parent's 1024 x 1024: one window) are multiples of 16 px (off that grid
          rounded down with the parent's warning) and ``window_size`` an even number of latent px, default 128
          (1024 px), stride 64;
        * ``guidance_scale`` is the guidance embedding's, read at every call (no CFG batch, so
          ``inversion_guidance_scale`` has nothing to set); ``caption_upsample_temperature`` rewrites the prompt
          once with the text encoder, as on the parent, before any window;
        * ``latents``, those a step-end callback sees and the ``output_type="latent"`` output are the unpatchified,
          normalised panorama latent `(batch * num_candidates, 32, H / 8, W / 8)` (the parent returns its packed
          tokens, which a panorama does not have, as on FLUX.1).

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or ``(images,)`` when
            ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        device = self._execution_device
        if caption_upsample_temperature:
            prompt = self.upsample_prompt(prompt, images=None, temperature=caption_upsample_temperature, device=device)
        cond, text_ids = self.encode_prompt(
            prompt=prompt,
            prompt_embeds=prompt_embeds,
            device=device,
            max_sequence_length=max_sequence_length,
            text_encoder_out_layers=text_encoder_out_layers,
        )
        conditioning = RowConditioning({"prompt_embeds": cond}, None, args.num_candidates)
        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=self._flux2_model_call(text_ids[:1], embeds_guidance=True),
            decode=self._flux2_decode,
            latent_dtype=cond.dtype,
            use_cfg=False,
        )
