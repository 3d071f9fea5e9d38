"""CDGSSD3PanoramaPipeline: coherent wide panoramas from Stable Diffusion 3 / 3.5 checkpoints by guided search.

Subclasses the living ``StableDiffusion3Pipeline`` (its three text encoders, LoRA loaders, CPU offload, VAE slicing /
tiling); only ``__call__`` is overridden and the panorama body is the one every panorama
pipeline shares, with the flow backbones' hooks (:class:`~cdgs_gen.pipelines.flow_body.FlowPanoramaMixin`):

* windows over the latent `(B, 16, H / 8, W / 8)` in multiples of the transformer's ``patch_size``; SD3's patch
  embedding crops its positional table to each window's size (centred, as for any image of that size), so every
  window carries window-local positions;
* the scheduler's own schedule (static shift 3.0 for SD3 / 3.5 medium and large; a dynamic shift, where configured,
  computed for one window's token count);
* true classifier-free guidance over the CLIP-L + CLIP-G + T5 embeddings (``guidance_scale > 1``), one CFG pair
  per window row, as the parent batches it;
* the decode ``z / scaling_factor + shift_factor``.

Skip-layer guidance and the IP adapter are not offered (refused in one line). Absolute imports only.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import StableDiffusion3Pipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS, FlowPanoramaMixin
from cdgs_gen.pipelines.panorama_body import CDGSPanoramaPipelineOutput

__all__ = ["CDGSSD3PanoramaPipeline", "CDGSPanoramaPipelineOutput", "FLOW_PANORAMA_METHODS"]


class CDGSSD3PanoramaPipeline(FlowPanoramaMixin, StableDiffusion3Pipeline):
    r"""Panoramas of any width from an SD3 / SD3.5 checkpoint by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> model = "stabilityai/stable-diffusion-3.5-medium"
        >>> pipe = CDGSSD3PanoramaPipeline.from_pretrained(model, torch_dtype=torch.bfloat16).to("cuda")
        >>> out = pipe("a photo of a mountain range at twilight", height=1024, width=4096, method="cdgs")
        >>> out.images[0].save("pano.png")
        ```
    """

    _secondary_prompts = ("prompt_2", "prompt_3")

    @property
    def _latent_multiple(self) -> int:
        return int(self.transformer.config.patch_size)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        prompt_2: str | list[str] | None = None,
        prompt_3: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 28,
        guidance_scale: float = 7.0,
        negative_prompt: str | list[str] | None = None,
        negative_prompt_2: str | list[str] | None = None,
        negative_prompt_3: str | list[str] | None = None,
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
        joint_attention_kwargs: dict[str, Any] | None = None,
        clip_skip: int | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        max_sequence_length: int = 256,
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
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        image=None,
        image_position: int | str | list | None = None,
        anchor_blend: int = 0,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates SD3 / SD3.5 panoramas (around ``image`` when given, as ``CDGSPanoramaPipeline``).

        Arguments are those of ``StableDiffusion3Pipeline`` (``sigmas``, ``mu``, skip-layer guidance and the IP
        adapter are not offered) plus the panorama ones of ``CDGSPanoramaPipeline.__call__`` (``method``: every one
        but ``"syncdiffusion"``). ``height`` / ``width`` (default the parent's 1024 x 1024: one window) are
        multiples of 16 px and ``window_size`` a multiple of the patch size (2) in latent px, default 128 (1024 px,
        the model's size), stride 64: a 1024x4096 panorama has 7 windows. ``latents`` and a step-end callback's
        ``latents`` are `(batch * num_candidates, 16, H / 8, W / 8)`.

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or ``(images,)`` when
            ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        self._skip_layer_guidance_scale = 0.0
        lora_scale = joint_attention_kwargs.get("scale", None) if joint_attention_kwargs is not None else None
        cond, uncond, pooled, uncond_pooled = self.encode_prompt(
            prompt=prompt,
            prompt_2=prompt_2,
            prompt_3=prompt_3,
            negative_prompt=negative_prompt,
            negative_prompt_2=negative_prompt_2,
            negative_prompt_3=negative_prompt_3,
            do_classifier_free_guidance=self.do_classifier_free_guidance,
            prompt_embeds=prompt_embeds,
            negative_prompt_embeds=negative_prompt_embeds,
            pooled_prompt_embeds=pooled_prompt_embeds,
            negative_pooled_prompt_embeds=negative_pooled_prompt_embeds,
            device=self._execution_device,
            clip_skip=self.clip_skip,
            num_images_per_prompt=1,
            max_sequence_length=max_sequence_length,
            lora_scale=lora_scale,
        )
        positive = {"prompt_embeds": cond, "pooled_projections": pooled}
        negative = None
        if self.do_classifier_free_guidance:
            negative = {"prompt_embeds": uncond, "pooled_projections": uncond_pooled}
        conditioning = RowConditioning(positive, negative, args.num_candidates, placement=self._placement(args))

        def transformer_call(model_in, t, kw):
            timestep = torch.as_tensor(t, device=model_in.device).expand(model_in.shape[0])
            return self.transformer(
                hidden_states=model_in,
                timestep=timestep,
                encoder_hidden_states=kw["prompt_embeds"],
                pooled_projections=kw["pooled_projections"],
                joint_attention_kwargs=self.joint_attention_kwargs,
                return_dict=False,
            )[0]

        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=transformer_call,
            decode=self._flow_decode,
            latent_dtype=cond.dtype,
            callback_names={
                "prompt_embeds": "prompt_embeds",
                "negative_prompt_embeds": "prompt_embeds",
                "pooled_prompt_embeds": "pooled_projections",
            },
        )
