"""CDGSFlux2KleinPanoramaPipeline: wide panoramas from FLUX.2 [klein] checkpoints (4B / 9B, base and step-distilled)
by guided search.

Subclasses the living ``Flux2KleinPipeline`` (Qwen3 prompt encoding, LoRA loaders, CPU offload); ``__call__`` is
the pipeline's. The latent layout is FLUX.2's, shared with [dev]
(:class:`~cdgs_gen.pipelines.flux2_body.Flux2PanoramaMixin`); what [klein] adds is CFG against the empty prompt (the
parent's negative), on for ``guidance_scale > 1`` unless the checkpoint is step-distilled (``is_distilled``).

Absolute imports only, so the file also loads as a diffusers ``custom_pipeline``.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import Flux2KleinPipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS
from cdgs_gen.pipelines.flux2_body import Flux2PanoramaMixin
from cdgs_gen.pipelines.panorama_body import CDGSPanoramaPipelineOutput

__all__ = ["CDGSFlux2KleinPanoramaPipeline", "CDGSPanoramaPipelineOutput", "FLOW_PANORAMA_METHODS"]


class CDGSFlux2KleinPanoramaPipeline(Flux2PanoramaMixin, Flux2KleinPipeline):
    r"""Panoramas of any width from a FLUX.2 [klein] checkpoint by CDGS.

    Example:
        ```py
        >>> pipe = CDGSFlux2KleinPanoramaPipeline.from_pretrained(
        ...     "black-forest-labs/FLUX.2-klein-4B", torch_dtype=torch.bfloat16
        ... )
        >>> pipe.enable_model_cpu_offload()
        >>> out = pipe(prompt="a mountain range at dusk", height=1024, width=4096, num_inference_steps=4)
        >>> out.images[0].save("pano.png")
        ```
    """

    def _returned_latents(self, latents: torch.Tensor) -> torch.Tensor:
        return self._vae_latents(latents)  # the parent returns the de-normalised VAE latent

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
        negative_prompt_embeds: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        attention_kwargs: dict[str, Any] | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        max_sequence_length: int = 512,
        text_encoder_out_layers: tuple[int, ...] = (9, 18, 27),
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
        r"""Generates FLUX.2 [klein] panoramas.

        Arguments are those of ``Flux2KleinPipeline`` (``sigmas`` is not offered; ``image``, the parent's reference
        images, is refused) plus the panorama ones of ``CDGSPanoramaPipeline.__call__`` (``method``: every one but
        ``"syncdiffusion"``; no ``image_position``: FLUX.2's ``image`` is not an image to extend). Differences:

        * ``height`` / ``width`` (default the parent's 1024 x 1024: one window) are multiples of 16 px (off that grid
          rounded down with the parent's warning) and ``window_size`` an even number of latent px, default 128
          (1024 px), stride 64;
        * ``guidance_scale > 1`` runs CFG against the empty prompt (ignored by the step-distilled checkpoints, which
          run 4 steps); ``inversion_guidance_scale`` is given on the same scale;
        * ``latents`` are the unpatchified, normalised panorama latent `(batch * num_candidates, 32, H / 8, W / 8)`,
          and so are those a step-end callback sees.

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or ``(images,)`` when
            ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        device = self._execution_device
        encode = dict(
            device=device, max_sequence_length=max_sequence_length, text_encoder_out_layers=text_encoder_out_layers
        )
        cond, text_ids = self.encode_prompt(prompt=prompt, prompt_embeds=prompt_embeds, **encode)
        negative = None
        if self.do_classifier_free_guidance:
            empty = [""] * len(prompt) if isinstance(prompt, list) else ""  # the parent's negative prompt
            uncond, _ = self.encode_prompt(prompt=empty, prompt_embeds=negative_prompt_embeds, **encode)
            negative = {"prompt_embeds": uncond}  # one row for a batch of prompt embeds: repeated by the rows
        conditioning = RowConditioning({"prompt_embeds": cond}, negative, args.num_candidates)

        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=self._flux2_model_call(text_ids[:1]),  # every prompt's ids: (0, 0, 0, token)
            decode=self._flux2_decode,
            latent_dtype=cond.dtype,
        )
