"""CDGSHunyuanVideo15LongVideoPipeline: long videos from HunyuanVideo 1.5 by temporal composition with guided search.

Subclasses the living ``HunyuanVideo15Pipeline`` (Qwen2.5-VL and ByT5 prompt encoding, the causal 16x VAE, CPU
offload); ``__call__`` is the pipeline's, on the long-video body (``video_body.CDGSVideoMixin``). What HunyuanVideo 1.5
brings: the latent with its zero image condition and mask beside it (2C + 1 channels) and zero image embeddings, as the
parent's text-to-video call gives them, and four text tensors (the MLLM's and the glyph ByT5's embeddings, with masks),
by row; its guidance is the ``guider`` component's (``ClassifierFreeGuidance``: scale, formulation, rescale),
``guidance_scale`` overriding its scale for one call; the parent's sigmas ``linspace(1, 0, T + 1)[:-1]``; latents ``z *
scaling_factor`` both ways; the native 121-frame window. Absolute imports only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from diffusers import HunyuanVideo15Pipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import check_cfg_guider, guider_cfg
from cdgs_gen.pipelines.flow_body import flow_schedule
from cdgs_gen.pipelines.video_body import CDGSLongVideoPipelineOutput, CDGSVideoMixin

__all__ = ["CDGSHunyuanVideo15LongVideoPipeline", "CDGSLongVideoPipelineOutput"]

HUNYUAN_NATIVE_FRAMES = 121  # HunyuanVideo15Pipeline's default num_frames (31 latent frames)
TEXT_KEYS = ("prompt_embeds", "prompt_mask", "prompt_embeds_2", "prompt_mask_2")


class CDGSHunyuanVideo15LongVideoPipeline(CDGSVideoMixin, HunyuanVideo15Pipeline):
    r"""Videos many times longer than HunyuanVideo 1.5's native 121-frame clip, by CDGS.

    Example:
        ```py
        >>> model = "hunyuanvideo-community/HunyuanVideo-1.5-Diffusers-480p_t2v"
        >>> pipe = CDGSHunyuanVideo15LongVideoPipeline.from_pretrained(model, torch_dtype=torch.bfloat16).to("cuda")
        >>> out = pipe("a red fox trotting through fresh snow", num_frames=481)
        >>> export_to_video(out.frames[0], "long.mp4", fps=24)
        ```
    """

    _cdgs_scheduler = "flow-euler"
    _native_frames = HUNYUAN_NATIVE_FRAMES
    _channels_first_noise = True
    _callback_tensor_inputs = ["latents", "prompt_embeds", "negative_prompt_embeds"]
    _guidance_scale_optional = True  # None: the guider's scale

    @property
    def guidance_scale(self) -> float:
        return self._guidance_scale  # the call's CFG weight (the guider's scale, or the call's guidance_scale)

    @property
    def guidance_rescale(self) -> float:
        return float(self.guider.guidance_rescale)  # the shared CFG predictor applies it as the guider does

    def _latent_channels(self) -> int:
        return self.vae.config.latent_channels

    def _default_size(self) -> tuple[int, int]:
        return self.video_processor.calculate_default_height_width(
            self.default_aspect_ratio[1], self.default_aspect_ratio[0], self.target_size
        )

    def _set_schedule(self, scheduler, num_inference_steps: int, args, device=None) -> None:
        sigmas = np.linspace(1.0, 0.0, num_inference_steps + 1)[:-1]  # the parent's
        # the shift is static on the shipped scheduler; a dynamic one is shifted for one window's tokens
        flow_schedule(scheduler, num_inference_steps, self._window_positions(args), sigmas, device)

    def _encode_clip(self, clip: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return z * self.vae.config.scaling_factor

    def _decode_video(self, z: torch.Tensor) -> torch.Tensor:
        z = z.permute(0, 2, 1, 3, 4).to(self.vae.dtype) / self.vae.config.scaling_factor  # (B, C, F, h, w)
        return self.vae.decode(z, return_dict=False)[0]

    def _check_cdgs(self, args) -> None:
        """The callback names and the guider (what the parent's ``__call__`` does not check), then the long video's."""
        self._check_callback_names(args)
        check_cfg_guider(self.guider)
        super()._check_cdgs(args)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        negative_prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_frames: int = 481,
        num_inference_steps: int = 50,
        guidance_scale: float | None = None,
        num_videos_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        prompt_embeds_mask: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds_mask: torch.Tensor | None = None,
        prompt_embeds_2: torch.Tensor | None = None,
        prompt_embeds_mask_2: torch.Tensor | None = None,
        negative_prompt_embeds_2: torch.Tensor | None = None,
        negative_prompt_embeds_mask_2: torch.Tensor | None = None,
        output_type: str = "np",
        return_dict: bool = True,
        attention_kwargs: dict[str, Any] | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        window_frames: int | None = None,
        stride: int | None = None,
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
        first_latent_weight: float = 0.1,
        vae_tiling_decode: bool = False,
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        video=None,
        image=None,
        keyframes: dict | None = None,
        anchor_blend: int = 0,
        frame_sink=None,
        stream_chunk_frames: int | None = None,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates long HunyuanVideo 1.5 videos (continuing ``video``, from ``image``, through ``keyframes``, or
        streamed). Arguments are those of ``HunyuanVideo15Pipeline`` (``sigmas`` is not offered) plus the long-video
        ones of ``CDGSLongVideoPipeline.__call__``, the step-end callbacks and ``guidance_scale`` (None: the
        ``guider``'s scale; a number: that scale for this call). ``num_frames`` is any 4k+1 (default 481, four native
        clips); the window is the native clip (121 frames = 31 latent frames), the stride half of it; height / width
        default to the parent's (16:9 at the transformer's target size). ``latents`` and the latents a step-end
        callback sees are `(batch * num_candidates, F_latent, C, h, w)`.

        Returns:
            :class:`~cdgs_gen.pipelines.video_body.CDGSLongVideoPipelineOutput`, or ``(frames,)`` when
            ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        device = self._start_video(args)
        do_cfg, weight = guider_cfg(self.guider, guidance_scale)
        self._guidance_scale = weight
        # the rows the encoder makes: one per prompt (a prompt schedule's included) or per given embedding
        rows = len(prompt) if isinstance(prompt, list) else 1 if prompt_embeds is None else prompt_embeds.shape[0]
        encode = dict(device=device, dtype=self.transformer.dtype, batch_size=rows, num_videos_per_prompt=1)
        given = ("prompt_embeds", "prompt_embeds_mask", "prompt_embeds_2", "prompt_embeds_mask_2")

        def encoded(text, *embeds):  # the four text tensors by row, as the encoder returns them
            return dict(zip(TEXT_KEYS, self.encode_prompt(text, **encode, **dict(zip(given, embeds)))))

        cond = encoded(prompt, prompt_embeds, prompt_embeds_mask, prompt_embeds_2, prompt_embeds_mask_2)
        uncond = None
        if do_cfg:  # one negative prompt for every prompt, or one each
            negative = [negative_prompt] * rows if isinstance(negative_prompt, str) else negative_prompt
            negatives = (negative_prompt_embeds, negative_prompt_embeds_mask, negative_prompt_embeds_2)
            uncond = encoded(negative, *negatives, negative_prompt_embeds_mask_2)
        image_embeds = torch.zeros(
            1, self.vision_num_semantic_tokens, self.vision_states_dim, dtype=self.transformer.dtype, device=device
        )

        def transformer_call(model_in, t, kw):
            hidden = model_in.permute(0, 2, 1, 3, 4).to(self.transformer.dtype)  # (N, C, F, h, w)
            n, _, f, h, w = hidden.shape
            condition = hidden.new_zeros(n, hidden.shape[1] + 1, f, h, w)  # the t2v call's image latent and mask
            out = self.transformer(
                hidden_states=torch.cat([hidden, condition], dim=1),
                image_embeds=image_embeds.expand(n, -1, -1),
                timestep=torch.as_tensor(t, device=hidden.device).expand(n).to(hidden.dtype),
                encoder_hidden_states=kw["prompt_embeds"],
                encoder_attention_mask=kw["prompt_mask"],
                encoder_hidden_states_2=kw["prompt_embeds_2"],
                encoder_attention_mask_2=kw["prompt_mask_2"],
                attention_kwargs=self.attention_kwargs,
                return_dict=False,
            )[0]
            return out.float().permute(0, 2, 1, 3, 4)

        return self._generate_video(
            args,
            config,
            cond,
            uncond,
            model_call=transformer_call,
            cfg_scale=weight,
        )
