"""CDGSLongVideoPipeline: long, subject-consistent videos from CogVideoX by temporal composition with guided search.

Subclasses the living ``CogVideoXPipeline`` (T5 prompt encoding, the causal VAE, LoRA loading, CPU offload); only
``__call__`` is overridden and the denoising is the domain-agnostic core. Windows run along
the latent frames; each window is a native-length clip that sees positions 0..L-1, as in training (2B: sin-cos
positions recomputed by the patch embedding for the window; 5B / 1.5: rotary embeddings built once for the window).

The causal VAE makes latent frame 0 of a clip stand for one pixel frame and every later latent for four. A window
that starts mid-video hands the model, at its first position, a four-frame latent where it expects an image latent.
Every such frame is also inside the previous window at an interior position (stride < window), so the merge trusts
that window more there: the first latent of a window starting mid-video gets weight ``first_latent_weight``
(default 0.1; 1.0 treats it like any other position). Absolute imports only.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import CogVideoXPipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.video_body import (  # noqa: F401  (the output class and the CFG rule: public names here)
    CDGSLongVideoPipelineOutput,
    CDGSVideoMixin,
    dynamic_guidance_scale,
)

__all__ = ["CDGSLongVideoPipeline", "CDGSLongVideoPipelineOutput"]


class CDGSLongVideoPipeline(CDGSVideoMixin, CogVideoXPipeline):
    r"""Videos many times longer than CogVideoX's native clip, by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> pipe = CDGSLongVideoPipeline.from_pretrained("zai-org/CogVideoX-2b", torch_dtype=torch.float16).to("cuda")
        >>> out = pipe("a golden retriever running on a beach", num_frames=349, method="cdgs", num_candidates=10)
        >>> export_to_video(out.frames[0], "long.mp4", fps=8)
        ```
    """

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        negative_prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_frames: int = 349,
        num_inference_steps: int = 30,
        guidance_scale: float = 6.0,
        use_dynamic_cfg: bool = False,
        num_videos_per_prompt: int = 1,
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
        max_sequence_length: int = 226,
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
        r"""Generates long videos (continuing ``video`` or ``image``, through ``keyframes``, when given).

        Args:
            prompt, negative_prompt, height, width, num_inference_steps, guidance_scale, use_dynamic_cfg,
            generator, prompt_embeds, negative_prompt_embeds, output_type, return_dict, attention_kwargs,
            callback_on_step_end, callback_on_step_end_tensor_inputs, max_sequence_length:
                as in ``CogVideoXPipeline``; dynamic CFG is computed from the step index. ``generator`` is one
                generator, one per output video or one per candidate (batch x num_candidates).
            num_frames: pixel frames, of the form 4k+1 (349 = 88 latent frames, the paper's length).
            num_videos_per_prompt: how many of the population to return per prompt, best first.
            eta, return_history: flat knobs (None keeps ``search``'s value, else 0.0 / False); ``eta > 0`` needs a
                scheduler whose step takes it: CogVideoXDPMScheduler or DDIMScheduler (CogVideoXDDIM's step adds no
                noise and is refused with eta > 0).
            latents: `(batch * num_candidates, F_latent, C, H / 8, W / 8)` initial noise.
            window_frames: window length in latent frames (default the native clip: 13 for 49-frame models).
            stride: latent frames between windows (default ceil(window / 2), e.g. 7 for 13).
            method: ``"cdgs"`` (default), ``"multidiffusion"`` (= GSC / Gen-L-Video), ``"resample"``,
                ``"spotdiffusion"`` or ``"sequential"``; default ``search.method`` when ``search`` is given.
            num_candidates, elite_fraction, max_resample, exploration_end, pruning_end, inversion_fraction: flat CDGS
                knobs; None keeps ``search``'s value (or ``CDGSConfig.video()``'s). ``CDGSConfig.paper_video()`` is
                the paper's setting (B = 10, K = 0.4 B, U_T = 10, k_e = 0.3, k_p = 0.6, P = T / 2).
            max_batch_windows: most windows per transformer call (each a CFG pair); None = all, halving on OOM.
            return_history: keep the per-step search records.
            prompt_layout: ``"batch"`` or ``"time"`` (a prompt schedule: the list is placed along the video and each
                window uses the embedding at its centre, interpolated between neighbours).
            first_latent_weight: merge weight of the first latent of windows that start mid-video (see module doc).
            vae_tiling_decode: decode with the VAE's spatial tiling (for 720p and up on small GPUs).
            search: a :class:`~cdgs_gen.CDGSConfig` with every search setting; the flat knobs, when set, override it.
            inversion_guidance_scale: the guidance scale the curvature scores (prunes, final ranking) are measured at:
                None (default) the call's ``guidance_scale`` for the whole call, whatever the dynamic CFG schedule
                gives the sampler at that step; a number; or ``"sampling"`` (the sampler's scale of the moment).

            video: frames to continue (a list of PIL images / arrays, an `(F, H, W, 3)` array or an `(F, 3, H, W)`
                tensor in [0, 1]), 4k+1 of them at the output's size: they are encoded by the causal VAE and their
                latent frames (0..k) are held fixed while the rest is generated after them.
            image: a first frame to start from (a one-frame ``video``); not with ``video``.
            keyframes: frame index -> image, frames at 0 or multiples of 4 (one latent each; a keyframe at 4k is
                held over frames 4k-3..4k, the frames that latent stands for in the causal VAE).
            anchor_blend: frames of ``video`` next to the generated ones that are re-rendered with them (a multiple of
                4: whole latent frames), held for a ramp of the levels and then generated. 0 (default): all held.
            frame_sink: streaming: a callable that receives the video's frames, an `(F, H, W, 3)` float array in
                [0, 1] at a time, as soon as they are final (e.g. a video writer's append). The video is generated in
                chunks, each holding the previous chunk's last latent frames as anchors, so memory stays flat however
                long ``num_frames`` is; the output's ``frames`` is then None. One prompt, one video, batch layout.
            stream_chunk_frames: pixel frames per stream chunk, 4k+1 (default two windows: 101 for 13-latent windows).
            parallel: spread this one generation over the processes of a torch.distributed group (``accelerate
                launch`` / ``torchrun``; every process makes the same call with the same seeds): ``"candidates"``
                deals the population to the processes, ``"windows"`` splits every model call's windows (for fewer
                candidates than processes); a :class:`cdgs_gen.SearchGroup` names another group. The result is
                decoded on process 0 only; on the others ``frames`` is None (and only
                process 0 calls ``frame_sink``).
            callback_on_estimate: ``callback_on_estimate(pipe, i, x0)`` after the model is asked at each step
                ``i``, with every candidate's Tweedie estimate of the clean latents `x0` (batch x num_candidates
                first; in the sequential composition after each window, the finished part, ``i`` = windows done):
                previews of the search at no extra model call (the app decodes them).
            callback_on_prune: ``callback_on_prune(pipe, record)`` after each prune, with its
                :class:`~cdgs_gen.StepRecord` (every candidate's score, the survivors), while the search runs.

        Returns:
            :class:`CDGSLongVideoPipelineOutput`, or ``(frames,)`` when ``return_dict=False`` (as the parent).
        """
        args, config = self._begin_call(locals())
        device = self._start_video(args)
        do_cfg = guidance_scale > 1.0
        given = dict(prompt_embeds=prompt_embeds, negative_prompt_embeds=negative_prompt_embeds, device=device)
        given["max_sequence_length"] = max_sequence_length
        cond, uncond = self.encode_prompt(prompt, negative_prompt, do_cfg, num_videos_per_prompt=1, **given)
        window, cfg = args.window_frames, self.transformer.config
        rotary = (
            self._prepare_rotary_positional_embeddings(args.height, args.width, window, device)
            if cfg.use_rotary_positional_embeddings
            else None
        )

        def transformer_call(model_in, t, kw):
            model_in = model_in.to(self.transformer.dtype)
            timestep = torch.as_tensor(t, device=model_in.device).expand(model_in.shape[0])
            return self.transformer(
                hidden_states=model_in,
                encoder_hidden_states=kw["prompt_embeds"],
                timestep=timestep,
                image_rotary_emb=rotary,
                attention_kwargs=self.attention_kwargs,
                return_dict=False,
            )[0].float()

        step_scale = scale_at = None
        if use_dynamic_cfg:  # CogVideoX's cosine schedule by step, computed where the branches are combined

            def step_scale(i):  # the body has set the schedule by the time the search asks
                return dynamic_guidance_scale(guidance_scale, i, len(self.scheduler.timesteps))

            index = {}  # level -> step, built once, at the first model call (the schedule is set by then)

            def scale_at(t):
                if not index:
                    index.update({float(level): i for i, level in enumerate(self.scheduler.timesteps)})
                return step_scale(index[float(t)])

        return self._generate_video(
            args,
            config,
            cond,
            uncond if do_cfg else None,
            model_call=transformer_call,
            scale_at=scale_at,
            step_scale=step_scale,
        )
