"""CDGSHunyuanVideo15LongVideoPipeline: long videos from HunyuanVideo 1.5 by temporal composition with guided search.

Subclasses the living ``HunyuanVideo15Pipeline`` (Qwen2.5-VL and ByT5 prompt encoding, the causal 16x VAE, CPU
offload); ``check_inputs`` and ``__call__`` are the pipeline's and the long-video body is the one CogVideoX, Wan and
LTX-Video run (:class:`~cdgs_gen.pipelines.video_body.CDGSVideoMixin`). What HunyuanVideo 1.5 brings:

* its transformer takes the latent with its (zero) image-condition latent and mask beside it (``2 C + 1``
  channels) and zero image embeddings, as the parent's text-to-video call gives them, and four text tensors: the
  MLLM's and the glyph (ByT5) embeddings with their masks; each window gets them by row;
* its guidance is a ``guider`` component (``ClassifierFreeGuidance``): its scale, formulation and rescale are read
  from it, and ``guidance_scale`` (an argument the parent does not have) overrides its scale for one call; the CFG
  pair runs as one batch;
* the schedule is the parent's sigmas ``linspace(1, 0, T + 1)[:-1]`` on the static shift of its scheduler; latents are
  ``z * scaling_factor`` both ways; the window is the native 121-frame clip (31 latent frames).

Absolute imports only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from diffusers import HunyuanVideo15Pipeline
from diffusers.guiders import ClassifierFreeGuidance

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.call import candidate_generators
from cdgs_gen.pipelines.conditioning import prompt_batch_size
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

    def _temporal_patch(self) -> int | None:
        p_t = int(self.transformer.config.patch_size_t)
        return None if p_t == 1 else p_t

    def _default_size(self) -> tuple[int, int]:
        return self.video_processor.calculate_default_height_width(
            self.default_aspect_ratio[1], self.default_aspect_ratio[0], self.target_size
        )

    def native_latent_frames(self) -> int:
        return (HUNYUAN_NATIVE_FRAMES - 1) // self.vae_scale_factor_temporal + 1

    def _set_schedule(self, scheduler, num_inference_steps: int, args, device=None) -> None:
        sigmas = np.linspace(1.0, 0.0, num_inference_steps + 1)[:-1]  # the parent's
        # the shift is static on the shipped scheduler; a dynamic one is shifted for one window's tokens
        s = self.vae_scale_factor_spatial
        tokens = args.window_frames * (args.height // s) * (args.width // s)
        flow_schedule(scheduler, num_inference_steps, tokens, sigmas, device)

    def _encode_clip(self, clip: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return z * self.vae.config.scaling_factor

    def _decode_video(self, z: torch.Tensor) -> torch.Tensor:
        z = z.permute(0, 2, 1, 3, 4).to(self.vae.dtype) / self.vae.config.scaling_factor  # (B, C, F, h, w)
        return self.vae.decode(z, return_dict=False)[0]

    def _initial_latents(self, population: int, num_frames: int, args, dtype, device, generator, latents=None):
        if latents is not None:
            return latents.to(device=device, dtype=dtype)
        noise = self.prepare_latents(
            population, self._latent_channels(), args.height, args.width, num_frames, dtype, device, generator
        )
        return noise.permute(0, 2, 1, 3, 4)

    def _cfg_weight(self, guidance_scale: float | None) -> tuple[bool, float]:
        """Whether CFG runs and its weight on ``uncond + w (cond - uncond)``: the guider's rule (off when disabled or
        at the identity scale; ``use_original_formulation``'s ``cond + s (cond - uncond)`` is ``w = s + 1``)."""
        g = self.guider
        scale = float(g.guidance_scale if guidance_scale is None else guidance_scale)
        original = bool(g.use_original_formulation)
        on = bool(g._enabled) and not np.isclose(scale, 0.0 if original else 1.0)
        return on, scale + 1 if original else scale

    def check_inputs(
        self,
        prompt,
        height,
        width,
        negative_prompt=None,
        prompt_embeds=None,
        negative_prompt_embeds=None,
        prompt_embeds_mask=None,
        negative_prompt_embeds_mask=None,
        prompt_embeds_2=None,
        prompt_embeds_mask_2=None,
        negative_prompt_embeds_2=None,
        negative_prompt_embeds_mask_2=None,
        callback_on_step_end_tensor_inputs=None,
        cdgs=None,
    ):
        """The parent's checks, then (given ``cdgs``, the call) the callback names, the guider and the long video's."""
        if cdgs is None:
            texts = (prompt_embeds, negative_prompt_embeds, prompt_embeds_mask, negative_prompt_embeds_mask)
            seconds = (prompt_embeds_2, prompt_embeds_mask_2, negative_prompt_embeds_2, negative_prompt_embeds_mask_2)
            return super().check_inputs(prompt, height, width, negative_prompt, *texts, *seconds)
        names = callback_on_step_end_tensor_inputs or []
        if any(n not in self._callback_tensor_inputs for n in names):
            raise ValueError(
                f"`callback_on_step_end_tensor_inputs` has to be in {self._callback_tensor_inputs}, but found "
                f"{[n for n in names if n not in self._callback_tensor_inputs]}"
            )
        g = self.guider
        if type(g) is not ClassifierFreeGuidance or (g._start, g._stop) != (0.0, 1.0):
            raise ValueError(
                "`guider` must be a ClassifierFreeGuidance over every step (start 0, stop 1) for the CDGS pipeline, "
                f"got {type(g).__name__} (start {getattr(g, '_start', None)}, stop {getattr(g, '_stop', None)})."
            )
        self._check_cdgs(cdgs)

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
        frame_sink=None,
        stream_chunk_frames: int | None = None,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates long HunyuanVideo 1.5 videos (continuing ``video``, from ``image``, through ``keyframes``, or
        streamed).

        Arguments are those of ``HunyuanVideo15Pipeline`` (``sigmas`` is not offered) plus the long-video ones of
        ``CDGSLongVideoPipeline.__call__``, the step-end callbacks and ``guidance_scale`` (None: the ``guider``'s
        scale; a number: that scale for this call). ``num_frames`` is any 4k+1 (default 481, four native clips); the
        window is the native clip (121 frames = 31 latent frames), the stride half of it; height / width default to
        the parent's (16:9 at the transformer's target size). ``latents`` and the latents a step-end callback sees are
        `(batch * num_candidates, F_latent, C, h, w)`.

        Returns:
            :class:`~cdgs_gen.pipelines.video_body.CDGSLongVideoPipelineOutput`, or ``(frames,)`` when
            ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        do_cfg, weight = self._cfg_weight(guidance_scale)
        self._guidance_scale = weight
        self._attention_kwargs = attention_kwargs
        self._current_timestep = None
        self._interrupt = False
        batch_size = prompt_batch_size(prompt, prompt_embeds, prompt_layout == "time")
        generator = candidate_generators(generator, batch_size, num_videos_per_prompt, args.num_candidates)
        device = self._execution_device
        # the rows the encoder makes: one per prompt (a prompt schedule's included) or per given embedding
        rows = len(prompt) if isinstance(prompt, list) else 1 if prompt_embeds is None else prompt_embeds.shape[0]
        encode = dict(device=device, dtype=self.transformer.dtype, batch_size=rows, num_videos_per_prompt=1)
        texts = dict(prompt_embeds=prompt_embeds, prompt_embeds_mask=prompt_embeds_mask)
        texts.update(prompt_embeds_2=prompt_embeds_2, prompt_embeds_mask_2=prompt_embeds_mask_2)
        cond = dict(zip(TEXT_KEYS, self.encode_prompt(prompt, **encode, **texts)))
        uncond = None
        if do_cfg:
            negatives = dict(prompt_embeds=negative_prompt_embeds, prompt_embeds_mask=negative_prompt_embeds_mask)
            negatives.update(
                prompt_embeds_2=negative_prompt_embeds_2, prompt_embeds_mask_2=negative_prompt_embeds_mask_2
            )
            if isinstance(negative_prompt, str):  # one negative prompt for every prompt
                negative_prompt = [negative_prompt] * rows
            uncond = dict(zip(TEXT_KEYS, self.encode_prompt(negative_prompt, **encode, **negatives)))
        image_embeds = torch.zeros(
            1, self.vision_num_semantic_tokens, self.vision_states_dim, dtype=self.transformer.dtype, device=device
        )

        def transformer_call(model_in, t, kw):
            self._current_timestep = t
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
            generator,
            device,
            model_call=transformer_call,
            scale_at=lambda t: self._guidance_scale,
            cfg_scale=weight,
        )
