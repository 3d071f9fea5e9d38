"""CDGSWanLongVideoPipeline: long videos from Wan 2.1 / 2.2 by temporal composition with guided search.

Subclasses the living ``WanPipeline`` (UMT5 prompt encoding, the causal Wan VAE, LoRA loading, CPU offload); only
``__call__`` is overridden, on the long-video body (:class:`~cdgs_gen.pipelines.video_body.CDGSVideoMixin`). What Wan
brings:

* the causal VAE's latent frames (4x temporal, 8x spatial; Wan 2.2 TI2V-5B's VAE 4x / 16x), handed to the model in its
  `(N, C, F, h, w)` layout; Wan's rotary positions come from its input's size, so every window sees positions 0..L-1 (a
  whole native clip, as in training);
* Wan 2.2 A14B's pair of experts: inside every window evaluation the transformer for its level is chosen by the
  checkpoint's ``boundary_ratio`` (``transformer`` at ``t >= boundary_ratio * num_train_timesteps``, else
  ``transformer_2``), with ``guidance_scale`` / ``guidance_scale_2``, as the parent does at every step;
* ``expand_timesteps`` (TI2V-5B): every token of the window gets its timestep;
* latents normalised with the VAE's ``latents_mean`` / ``latents_std`` both ways, as the parent and its image-to-video
  sibling;
* a cache hook enabled on ``transformer`` works (per row group, the body's ``ModelCaches``); one on ``transformer_2``
  is refused in one line.

Absolute imports only.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import WanPipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.video_body import CDGSLongVideoPipelineOutput, CDGSVideoMixin

__all__ = ["CDGSWanLongVideoPipeline", "CDGSLongVideoPipelineOutput"]

WAN_NATIVE_FRAMES = 81  # Wan 2.1 / 2.2's clip (21 latent frames); WanPipeline's default num_frames


class CDGSWanLongVideoPipeline(CDGSVideoMixin, WanPipeline):
    r"""Videos many times longer than Wan's native 81-frame clip, by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> model = "Wan-AI/Wan2.1-T2V-1.3B-Diffusers"
        >>> pipe = CDGSWanLongVideoPipeline.from_pretrained(model, torch_dtype=torch.bfloat16).to("cuda")
        >>> out = pipe("a red fox trotting through fresh snow", num_frames=321, method="cdgs")
        >>> export_to_video(out.frames[0], "long.mp4", fps=16)
        ```
    """

    _cdgs_scheduler = "unipc"
    _native_frames = WAN_NATIVE_FRAMES
    _channels_first_noise = True
    _noise_dtype = torch.float32  # the parent draws float32 noise whatever the model's dtype

    # -- the body's hooks ------------------------------------------------------------------------------------------
    def _experts(self) -> list:
        return [m for m in (self.transformer, self.transformer_2) if m is not None]

    def _latent_channels(self) -> int:
        return self._experts()[0].config.in_channels

    def _temporal_patch(self) -> int:
        return int(self._experts()[0].config.patch_size[0])

    def _default_size(self) -> tuple[int, int]:
        return 480, 832  # WanPipeline's defaults (480p)

    def _latent_statistics(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.vae.config
        mean = torch.tensor(cfg.latents_mean).view(1, cfg.z_dim, 1, 1, 1).to(like.device, like.dtype)
        std = torch.tensor(cfg.latents_std).view(1, cfg.z_dim, 1, 1, 1).to(like.device, like.dtype)
        return mean, std

    def _encode_clip(self, clip: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        mean, std = self._latent_statistics(z)
        return (z - mean) / std

    def _decode_video(self, z: torch.Tensor) -> torch.Tensor:
        z = z.permute(0, 2, 1, 3, 4).to(self.vae.dtype)  # (B, C, F, h, w), Wan's layout
        mean, std = self._latent_statistics(z)
        return self.vae.decode(z * std + mean, return_dict=False)[0]

    def _check_cdgs(self, args) -> None:
        if self.transformer is None:
            raise ValueError("`transformer` is None: the CDGS Wan pipeline needs the (high-noise) transformer.")
        if self.transformer_2 is not None and getattr(self.transformer_2, "is_cache_enabled", False):
            raise ValueError(
                "a cache hook is enabled on `transformer_2`; the CDGS Wan pipeline keeps per-window cache states for "
                "`transformer` only: call `pipe.transformer_2.disable_cache()`."
            )
        super()._check_cdgs(args)

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        negative_prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_frames: int = 321,
        num_inference_steps: int = 50,
        guidance_scale: float = 5.0,
        guidance_scale_2: float | None = None,
        num_videos_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        output_type: str = "np",
        return_dict: bool = True,
        attention_kwargs: dict[str, Any] | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        max_sequence_length: int = 512,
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
        r"""Generates long Wan videos (continuing ``video``, from ``image``, through ``keyframes``, or streamed).

        Arguments are those of ``WanPipeline`` plus the long-video ones of ``CDGSLongVideoPipeline.__call__``
        (``use_dynamic_cfg`` is CogVideoX's and not offered). Differences: ``num_frames`` is any 4k+1 (default 321,
        four native clips), the window is Wan's native clip (81 frames = 21 latent frames) and the stride half of
        it; height / width default to 480 x 832. ``latents`` and the latents a step-end callback sees are
        `(batch * num_candidates, F_latent, C, h, w)` (frames before channels, as in the CogVideoX pipeline).
        ``guidance_scale_2`` is the low-noise expert's scale (Wan 2.2 A14B; default ``guidance_scale``).

        Returns:
            :class:`~cdgs_gen.pipelines.video_body.CDGSLongVideoPipelineOutput`, or ``(frames,)`` when
            ``return_dict=False`` (as the parent).
        """
        if self.config.boundary_ratio is not None and guidance_scale_2 is None:
            guidance_scale_2 = guidance_scale  # the parent's default
        args, config = self._begin_call(locals())
        device = self._start_video(args)
        self._guidance_scale_2 = guidance_scale_2
        do_cfg = guidance_scale > 1.0
        given = dict(prompt_embeds=prompt_embeds, negative_prompt_embeds=negative_prompt_embeds, device=device)
        given["max_sequence_length"] = max_sequence_length
        cond, uncond = self.encode_prompt(prompt, negative_prompt, do_cfg, 1, **given)
        ratio = self.config.boundary_ratio
        boundary = None if ratio is None else ratio * self.scheduler.config.num_train_timesteps

        def expert(t):
            """The parent's rule at every step: the high-noise transformer down to the boundary, then the low-noise
            one (Wan 2.1 has one)."""
            if boundary is None or float(t) >= boundary:
                return self.transformer, guidance_scale
            return self.transformer_2, guidance_scale_2

        p_t, p_h, p_w = self._experts()[0].config.patch_size

        def transformer_call(model_in, t, kw):
            model, _ = expert(t)
            hidden = model_in.permute(0, 2, 1, 3, 4).to(model.dtype)  # (N, C, F, h, w)
            n, _, f, h, w = hidden.shape
            timestep = torch.as_tensor(t, device=hidden.device).expand(n)
            if self.config.expand_timesteps:  # TI2V-5B: one timestep per token (all the same here: nothing is held)
                timestep = timestep[:, None].expand(n, (f // p_t) * (h // p_h) * (w // p_w))
            out = model(
                hidden_states=hidden,
                timestep=timestep,
                encoder_hidden_states=kw["prompt_embeds"],
                attention_kwargs=self.attention_kwargs,
                return_dict=False,
            )[0]
            return out.float().permute(0, 2, 1, 3, 4)

        two = boundary is not None  # each expert's CFG scale, where the branches are combined
        return self._generate_video(
            args,
            config,
            cond,
            uncond if do_cfg else None,
            model_call=transformer_call,
            scale_at=(lambda t: expert(t)[1]) if two else None,
            step_scale=(lambda i: expert(self.scheduler.timesteps[i])[1]) if two else None,
        )
