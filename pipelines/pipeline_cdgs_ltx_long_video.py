"""CDGSLTXLongVideoPipeline: long videos from LTX-Video by temporal composition with guided search.

Subclasses the living ``LTXPipeline`` (T5 prompt encoding with attention masks, the LTX VAE, LoRA loading, CPU
offload); only ``__call__`` is overridden, on the long-video body
(:class:`~cdgs_gen.pipelines.video_body.CDGSVideoMixin`). What LTX brings:

* windows along the latent frames of LTX's VAE (8x temporal, 32x spatial: 8k+1 pixel frames), each packed into LTX's
  tokens for its call with the window's own ``num_frames`` / ``height`` / ``width`` (rotary positions 0..L-1 of a
  native clip) and the parent's ``rope_interpolation_scale`` (temporal compression / ``frame_rate``);
* LTXPipeline's sigmas ``linspace(1, 1 / T, T)``, shifted for one window's sequence length (the model's);
* latents normalised with the VAE's ``latents_mean`` / ``latents_std`` and scaling factor both ways; a
  timestep-conditioned VAE (LTX 0.9.1+) decodes at ``decode_timestep`` with ``decode_noise_scale`` noise from a
  generator seeded 0, as the parent;
* CFG with ``guidance_rescale`` as the parent, the attention masks per row; no prompt schedule
  (``prompt_layout="time"``): LTX's attention masks cannot be interpolated between prompts.

Absolute imports only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from diffusers import LTXPipeline
from diffusers.utils.torch_utils import randn_tensor

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.flow_body import flow_schedule
from cdgs_gen.pipelines.video_body import CDGSLongVideoPipelineOutput, CDGSVideoMixin

__all__ = ["CDGSLTXLongVideoPipeline", "CDGSLongVideoPipelineOutput"]

LTX_NATIVE_FRAMES = 161  # LTXPipeline's default num_frames (21 latent frames)


class CDGSLTXLongVideoPipeline(CDGSVideoMixin, LTXPipeline):
    r"""Videos many times longer than LTX-Video's native 161-frame clip, by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> pipe = CDGSLTXLongVideoPipeline.from_pretrained("Lightricks/LTX-Video", torch_dtype=torch.bfloat16)
        >>> out = pipe.to("cuda")("a sailboat crossing a calm bay at dawn", width=704, height=480, num_frames=641)
        >>> export_to_video(out.frames[0], "long.mp4", fps=25)
        ```
    """

    _cdgs_scheduler = "flow-euler"
    _native_frames = LTX_NATIVE_FRAMES
    _batch_prompts_only = (
        "for LTX-Video: a prompt schedule interpolates embeddings between prompts, and LTX's attention masks cannot "
        "be interpolated."
    )

    # the body's names for the VAE factors (LTXPipeline calls them compression ratios)
    @property
    def vae_scale_factor_temporal(self) -> int:
        return self.vae_temporal_compression_ratio

    @property
    def vae_scale_factor_spatial(self) -> int:
        return self.vae_spatial_compression_ratio

    def _default_size(self) -> tuple[int, int]:
        return 512, 704  # LTXPipeline's defaults

    def _set_schedule(self, scheduler, num_inference_steps: int, args, device=None) -> None:
        sigmas = np.linspace(1.0, 1 / num_inference_steps, num_inference_steps)  # the parent's, shifted per window
        flow_schedule(scheduler, num_inference_steps, self._window_positions(args), sigmas, device)

    def _encode_clip(self, clip: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self._normalize_latents(z, self.vae.latents_mean, self.vae.latents_std, self.vae.config.scaling_factor)

    def _decode_video(self, z: torch.Tensor) -> torch.Tensor:
        z = z.permute(0, 2, 1, 3, 4)  # (B, C, F, h, w)
        z = self._denormalize_latents(z, self.vae.latents_mean, self.vae.latents_std, self.vae.config.scaling_factor)
        timestep = None
        if self.vae.config.timestep_conditioning:
            noise = randn_tensor(z.shape, torch.Generator(device=z.device).manual_seed(0), z.device, z.dtype)
            z = (1 - self._decode_noise_scale) * z + self._decode_noise_scale * noise  # seeded 0, as the parent
            timestep = torch.full((z.shape[0],), self._decode_timestep, device=z.device, dtype=z.dtype)
        return self.vae.decode(z.to(self.vae.dtype), timestep, return_dict=False)[0]

    def _initial_latents(self, population: int, num_frames: int, args, dtype, device, generator, latents=None):
        if latents is not None:
            return latents.to(device=device, dtype=torch.float32)
        s, t = self.vae_scale_factor_spatial, self.vae_scale_factor_temporal
        frames = (num_frames - 1) // t + 1
        shape = (population, self._latent_channels(), frames, args.height // s, args.width // s)
        # the parent draws this unpacked float32 noise, then packs it
        return randn_tensor(shape, generator=generator, device=device, dtype=torch.float32).permute(0, 2, 1, 3, 4)

    def _check_cdgs(self, args) -> None:
        for name in ("decode_timestep", "decode_noise_scale"):
            value = getattr(args, name)
            if value is not None and not (isinstance(value, (int, float)) and 0 <= value <= 1):
                raise ValueError(f"`{name}` must be a number in [0, 1] (one for every output), got {value!r}.")
        super()._check_cdgs(args)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        negative_prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_frames: int = 641,
        frame_rate: int = 25,
        num_inference_steps: int = 50,
        guidance_scale: float = 3.0,
        guidance_rescale: float = 0.0,
        num_videos_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        prompt_attention_mask: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        negative_prompt_attention_mask: torch.Tensor | None = None,
        decode_timestep: float = 0.0,
        decode_noise_scale: float | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        attention_kwargs: dict[str, Any] | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        max_sequence_length: int = 128,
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
        r"""Generates long LTX-Video videos (continuing ``video``, from ``image``, through ``keyframes``, or streamed).

        Arguments are those of ``LTXPipeline`` (``timesteps`` is not offered; ``decode_timestep`` /
        ``decode_noise_scale`` are one number for every output) plus the long-video ones of
        ``CDGSLongVideoPipeline.__call__`` (``use_dynamic_cfg`` is CogVideoX's and not offered). ``num_frames`` is
        any 8k+1 (default 641, four native clips); the window is LTX's native clip (161 frames = 21 latent frames),
        the stride half of it; height / width default to 512 x 704 (multiples of 32). ``latents`` and the latents a
        step-end callback sees are `(batch * num_candidates, F_latent, 128, H / 32, W / 32)`, unpacked.

        Returns:
            :class:`~cdgs_gen.pipelines.video_body.CDGSLongVideoPipelineOutput`, or ``(frames,)`` as the parent.
        """
        args, config = self._begin_call(locals())
        device = self._start_video(args)
        self._guidance_rescale = guidance_rescale
        self._decode_timestep = float(decode_timestep)
        self._decode_noise_scale = float(decode_timestep if decode_noise_scale is None else decode_noise_scale)
        given = dict(prompt_embeds=prompt_embeds, negative_prompt_embeds=negative_prompt_embeds, device=device)
        given.update(prompt_attention_mask=prompt_attention_mask, max_sequence_length=max_sequence_length)
        given["negative_prompt_attention_mask"] = negative_prompt_attention_mask
        cfg = self.do_classifier_free_guidance
        cond, cond_mask, uncond, uncond_mask = self.encode_prompt(prompt, negative_prompt, cfg, 1, **given)
        positive = {"prompt_embeds": cond, "prompt_attention_mask": cond_mask}
        negative = {"prompt_embeds": uncond, "prompt_attention_mask": uncond_mask}
        p, p_t = self.transformer_spatial_patch_size, self.transformer_temporal_patch_size
        spatial = self.vae_spatial_compression_ratio
        rope_interpolation_scale = (self.vae_temporal_compression_ratio / frame_rate, spatial, spatial)

        def transformer_call(model_in, t, kw):
            hidden = model_in.permute(0, 2, 1, 3, 4)  # (N, C, F, h, w)
            n, _, f, h, w = hidden.shape
            out = self.transformer(
                hidden_states=self._pack_latents(hidden, p, p_t).to(kw["prompt_embeds"].dtype),
                encoder_hidden_states=kw["prompt_embeds"],
                timestep=torch.as_tensor(t, device=hidden.device).expand(n),
                encoder_attention_mask=kw["prompt_attention_mask"],
                num_frames=f // p_t,
                height=h // p,
                width=w // p,
                rope_interpolation_scale=rope_interpolation_scale,
                attention_kwargs=self.attention_kwargs,
                return_dict=False,
            )[0].float()
            return self._unpack_latents(out, f // p_t, h // p, w // p, p, p_t).permute(0, 2, 1, 3, 4)

        return self._generate_video(args, config, positive, negative if cfg else None, model_call=transformer_call)
