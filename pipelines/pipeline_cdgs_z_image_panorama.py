"""CDGSZImagePanoramaPipeline: wide panoramas from Z-Image checkpoints (Z-Image, Z-Image-Turbo) by guided search.

Subclasses the living ``ZImagePipeline`` (Qwen3 prompt encoding, LoRA loaders, single-file loading, CPU offload);
``__call__`` is the pipeline's (with the checks the parent's makes: it has no ``check_inputs``), and the panorama body
is the one FLUX.1 and SD3 share (:class:`~cdgs_gen.pipelines.flow_body.FlowPanoramaMixin`). What Z-Image brings:

* its prompts are token sequences of their own lengths (a list of `(L_i, D)` tensors): the rows carry them padded
  with a mask, and each window's model call hands the transformer the list it expects; the transformer patches
  `2 x 2` latent px per token and counts positions from the window's corner, so each window is a whole image to it;
* its guidance is ``pos + s (pos - neg)`` with CFG on for ``s > 0`` (``guidance_scale=0`` for Turbo), which is
  the usual ``neg + w (pos - neg)`` at ``w = s + 1``; ``cfg_truncation`` turns it off where ``1 - t / 1000`` passes
  it, as in the parent;
* the model is asked at ``1 - t / 1000`` and predicts the negated velocity; the schedule is the parent's sigmas
  ``linspace(1, 1 / T, T)`` with the shift of one window's length (Z-Image-Turbo ships a static shift of 3).

Absolute imports only, so the file also loads as a diffusers ``custom_pipeline``.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import ZImagePipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning, masked_text_rows
from cdgs_gen.pipelines.flow_body import FLOW_PANORAMA_METHODS, FlowPanoramaMixin
from cdgs_gen.pipelines.panorama_body import CDGSPanoramaPipelineOutput

__all__ = ["CDGSZImagePanoramaPipeline", "CDGSPanoramaPipelineOutput", "FLOW_PANORAMA_METHODS"]


class CDGSZImagePanoramaPipeline(FlowPanoramaMixin, ZImagePipeline):
    r"""Panoramas of any width from a Z-Image checkpoint (base or the few-step Turbo) by CDGS.

    Example:
        ```py
        >>> pipe = CDGSZImagePanoramaPipeline.from_pretrained("Tongyi-MAI/Z-Image-Turbo", torch_dtype=torch.bfloat16)
        >>> pipe.enable_model_cpu_offload()
        >>> out = pipe("a mountain range at dusk", height=1024, width=4096, num_inference_steps=9, guidance_scale=0)
        >>> out.images[0].save("pano.png")
        ```
    """

    _latent_multiple = 2  # the transformer's 2 x 2 patches
    _linspace_sigmas = True  # get_default_z_image_sigmas
    _guidance_offset = 1  # pos + s (pos - neg) is CFG at w = s + 1
    _batch_prompts_only = "on Z-Image: its prompts are token sequences of their own lengths, not interpolated."

    def _default_window(self) -> int:
        return 1024 // self.vae_scale_factor  # the parent's default 1024-px image

    def _check_as_the_parent_call(self, args) -> None:
        """What the parent's ``__call__`` refuses (it has no ``check_inputs``): sizes off its 16-px grid, embeds
        without their negatives under CFG; and the callback names."""
        grid = self.vae_scale_factor * 2
        for name, value in (("Height", args.height), ("Width", args.width)):
            if isinstance(value, int) and value % grid != 0:
                raise ValueError(
                    f"{name} must be divisible by {grid} (got {value}). Please adjust the {name.lower()} to a "
                    f"multiple of {grid}."
                )
        if args.prompt is None and args.prompt_embeds is None:
            raise ValueError("Provide either `prompt` or `prompt_embeds`; both are None.")
        cfg = isinstance(args.guidance_scale, (int, float)) and args.guidance_scale > 0
        if args.prompt_embeds is not None and args.prompt is None and cfg and args.negative_prompt_embeds is None:
            raise ValueError(
                "When `prompt_embeds` is provided without `prompt`, `negative_prompt_embeds` must also be provided "
                "for classifier-free guidance."
            )
        self._check_callback_names(args)

    def _check_cdgs(self, args) -> None:
        for name in ("prompt_embeds", "negative_prompt_embeds"):
            embeds = getattr(args, name)
            if embeds is not None and not (
                isinstance(embeds, (list, tuple))
                and embeds
                and all(isinstance(e, torch.Tensor) and e.ndim == 2 for e in embeds)
            ):
                raise ValueError(f"`{name}` must be a list of (tokens, dim) tensors, one per prompt, as the parent's.")
        if args.cfg_normalization not in (False, 0, None):
            raise ValueError(
                f"`cfg_normalization` must be False, got {args.cfg_normalization!r}: it renormalises the guided "
                "prediction over the whole image, which no window sees."
            )
        truncation = args.cfg_truncation
        if not isinstance(truncation, (int, float)) or isinstance(truncation, bool):
            raise ValueError(f"`cfg_truncation` must be a number (1.0: guidance at every step), got {truncation!r}")
        super()._check_cdgs(args)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 50,
        guidance_scale: float = 5.0,
        cfg_normalization: bool = False,
        cfg_truncation: float = 1.0,
        negative_prompt: str | list[str] | None = None,
        num_images_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: list[torch.Tensor] | None = None,
        negative_prompt_embeds: list[torch.Tensor] | None = None,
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
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        image=None,
        image_position: int | str | list | None = None,
        anchor_blend: int = 0,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates Z-Image panoramas (around ``image`` when given, as ``CDGSPanoramaPipeline``).

        Arguments are those of ``ZImagePipeline`` (``sigmas`` is not offered) plus the panorama ones of
        ``CDGSPanoramaPipeline.__call__`` (``method``: every one but ``"syncdiffusion"``). Differences:

        * ``height`` / ``width`` (default the parent's 1024 x 1024: one window) are multiples of 16 px and
          ``window_size`` an even number of latent px, default 128 (1024 px), stride 64;
        * ``guidance_scale`` is Z-Image's ``s`` (CFG for ``s > 0``; Turbo runs ``0`` and 8-9 steps), and
          ``inversion_guidance_scale`` is given on the same scale; ``cfg_normalization`` is refused (it renormalises
          over the whole image), ``cfg_truncation`` works as on the parent;
        * ``prompt_layout`` is ``"batch"`` only; the ``prompt_embeds`` a step-end callback sees are the rows'
          `(rows, tokens, dim)` tensor, padded, negative rows first while CFG runs;
        * ``latents`` are `(batch * num_candidates, C, H / 8, W / 8)`, float32 as the parent draws them.

        Returns:
            :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaPipelineOutput`, or ``(images,)`` as the parent.
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        self._cfg_normalization, self._cfg_truncation = cfg_normalization, cfg_truncation
        device = self._execution_device
        if prompt_embeds is not None and prompt is None:  # as the parent: the embeds as given, nothing encoded
            cond, uncond = prompt_embeds, negative_prompt_embeds
        else:
            cond, uncond = self.encode_prompt(
                prompt=list(prompt) if isinstance(prompt, list) else prompt,  # the parent writes its chat text in
                negative_prompt=list(negative_prompt) if isinstance(negative_prompt, list) else negative_prompt,
                do_classifier_free_guidance=self.do_classifier_free_guidance,
                prompt_embeds=prompt_embeds,
                negative_prompt_embeds=negative_prompt_embeds,
                device=device,
                max_sequence_length=max_sequence_length,
            )
        cfg = self.do_classifier_free_guidance
        rows = masked_text_rows((cond, None), *([(uncond, None)] if cfg else []))  # one length: the CFG pair batches
        conditioning = RowConditioning(rows[0], rows[1] if cfg else None, args.num_candidates)

        def guidance_at(t) -> float:
            # the parent's cfg_truncation: no guidance once 1 - t / 1000 passes it (w = 1 is the positive branch)
            if float(self._cfg_truncation) <= 1 and (1000 - float(t)) / 1000 > float(self._cfg_truncation):
                return 1.0
            return float(self._guidance_scale) + self._guidance_offset

        def transformer_call(model_in, t, kw):
            n = model_in.shape[0]
            timestep = (1000 - torch.as_tensor(t, device=model_in.device).expand(n)) / 1000
            x = list(model_in.to(self.transformer.dtype).unsqueeze(2).unbind(dim=0))
            caps = [e[m] for e, m in zip(kw["prompt_embeds"], kw["prompt_mask"])]
            kwargs = {"joint_attention_kwargs": self._joint_attention_kwargs, "return_dict": False}
            out = self.transformer(x, timestep, caps, **kwargs)[0]
            return -torch.stack([o.float() for o in out]).squeeze(2).to(model_in.dtype)  # the negated velocity

        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=transformer_call,
            decode=self._flow_decode,
            latent_dtype=torch.float32,
            scale_at=guidance_at,
        )
