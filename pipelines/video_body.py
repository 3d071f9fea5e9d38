"""The long-video body (:class:`CDGSVideoMixin`): windows along the latent frames, a clip, an image or keyframes as
anchors, and streamed generation in chunks."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import PIL.Image
import torch
from diffusers.utils import BaseOutput, logging

from cdgs_gen import CDGSConfig, WindowCompositor, plan_windows
from cdgs_gen.config import METHODS_BY_KIND
from cdgs_gen.pipelines.call import CDGSPipelineMixin, candidate_generators, noise_scale_for_parent
from cdgs_gen.pipelines.conditioning import RowConditioning, prompt_batch_size
from cdgs_gen.pipelines.panorama_body import image_pixels, vae_tiling

logger = logging.get_logger(__name__)

VIDEO_METHODS = METHODS_BY_KIND["video"]


VIDEO_PROMPT_LAYOUTS = ("batch", "time")


VIDEO_SCHEDULERS = (
    "CogVideoXDDIMScheduler",
    "CogVideoXDPMScheduler",
    "DDIMScheduler",
    "FlowMatchEulerDiscreteScheduler",  # a flow-matching model (the demo worlds' flow form; Wan / LTX)
    "UniPCMultistepScheduler",
)


def video_pixels(video, name: str = "video") -> torch.Tensor:
    """Frames (a list of PIL images / `(H, W, 3)` arrays, an `(F, H, W, 3)` array, or an `(F, 3, H, W)` tensor; in
    [0, 1], uint8 arrays in 0..255) -> `(F, 3, H, W)` float in [-1, 1]."""
    is_stack = (isinstance(video, np.ndarray) and video.ndim == 4) or (
        isinstance(video, torch.Tensor) and video.ndim == 4 and video.shape[1] == 3
    )
    if not (isinstance(video, (list, tuple)) or is_stack):
        described = tuple(video.shape) if hasattr(video, "shape") else type(video).__name__
        raise ValueError(
            f"`{name}` must be a list of frames, an (F, H, W, 3) array or an (F, 3, H, W) tensor, got {described}."
        )
    if len(video) == 0:
        raise ValueError(f"`{name}` has no frames.")
    frames = [image_pixels(frame, f"{name}[{k}]") for k, frame in enumerate(video)]
    if len({tuple(f.shape) for f in frames}) > 1:
        raise ValueError(
            f"`{name}`: every frame must have the same size, got {sorted({f.shape[-2:] for f in frames})}."
        )
    return torch.cat(frames)


@dataclass
class VideoAnchor:
    """Pixel frames `(F, 3, H, W)` in [-1, 1] to encode with the causal VAE, and the latent frames they fix: the
    encoded latents ``take`` (a slice of the encoding) go to latent positions ``start`` onwards."""

    frames: torch.Tensor
    start: int
    take: slice

    @property
    def latent_frames(self) -> int:
        """How many latent frames it fixes: a clip's latents 0..k, or a still's one."""
        return len(range(self.frames.shape[0])[self.take])


def place_video_anchors(video, image, keyframes, num_frames: int, height: int, width: int, temporal: int):
    """Validates ``video`` / ``image`` / ``keyframes`` against the output's frames and size; each error names the
    argument. The causal VAE's first-latent rule: latent 0 stands for pixel frame 0 alone, latent k >= 1 for frames
    4k-3..4k (``temporal`` = 4). So ``video`` (the frames to continue) must have 4k+1 frames and fixes latents 0..k;
    ``image`` is a one-frame ``video``; a keyframe at frame 0 fixes latent 0, and one at frame f = 4k (k >= 1)
    fixes latent k, encoded as the image held still over frames 4k-3..4k (a still 4k+1-frame clip whose last latent
    is taken), so the output holds the keyframe for those four frames."""
    if video is not None and image is not None:
        raise ValueError("pass either `video` (frames to continue) or `image` (the first frame), not both.")
    anchors, fixed = [], set()

    def check_size(frames, name):
        if tuple(frames.shape[-2:]) != (height, width):
            raise ValueError(
                f"`{name}` frames are {frames.shape[-2]}x{frames.shape[-1]} px; the video is {height}x{width} "
                "(pass height / width to match, or resize the frames)."
            )

    if image is not None:
        video, video_name = [image], "image"
    else:
        video_name = "video"
    if video is not None:
        frames = video_pixels(video, video_name)
        check_size(frames, video_name)
        count = frames.shape[0]
        if (count - 1) % temporal:
            trimmed = (count - 1) // temporal * temporal + 1
            raise ValueError(
                f"`{video_name}` has {count} frames; the causal VAE needs {temporal}k+1 (1, 5, 9, ...): frame 0 is "
                f"one latent, every later {temporal} frames another. Trim it to {trimmed}."
            )
        if count > num_frames:
            raise ValueError(f"`{video_name}` has {count} frames, more than `num_frames`={num_frames}.")
        latents = (count - 1) // temporal + 1
        anchors.append(VideoAnchor(frames, 0, slice(0, latents)))
        fixed.update(range(latents))
    if keyframes is not None:
        if not isinstance(keyframes, dict) or not keyframes:
            raise ValueError(
                f"`keyframes` must be a non-empty dict of frame index -> image, got {type(keyframes).__name__}."
            )
        for index, frame in sorted(keyframes.items(), key=lambda kv: kv[0] if isinstance(kv[0], int) else -1):
            if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < num_frames:
                raise ValueError(f"`keyframes` index {index!r} must be an int frame in [0, {num_frames - 1}].")
            if index % temporal:
                below = index // temporal * temporal
                raise ValueError(
                    f"`keyframes` frame {index} is not on the latent grid: a keyframe fixes one latent, at frame 0 or "
                    f"a multiple of {temporal} (e.g. {below} or {below + temporal})."
                )
            pixels = image_pixels(frame, f"keyframes[{index}]")
            check_size(pixels, f"keyframes[{index}]")
            k = index // temporal
            if k in fixed:
                raise ValueError(
                    f"`keyframes` frame {index} (latent {k}) is already fixed by `{video_name}` or another keyframe."
                )
            fixed.add(k)
            still = pixels.expand(1 + temporal if k else 1, -1, -1, -1)
            anchors.append(VideoAnchor(still, k, slice(-1, None)))
    return anchors


def paste_frames(decoded: torch.Tensor, placed: list[VideoAnchor], anchors, temporal: int) -> torch.Tensor:
    """Decoded frames `(B, 3, F, H, W)` in [-1, 1] with the user's own frames where a latent frame is held exactly
    (a clip's frames, the image, each keyframe over the frames its latent stands for, as it is held), and over a
    blend those frames mixed in by the share of the levels each latent frame was held for (``anchors.release``)."""
    weight = anchors.held_share.to(decoded).reshape(-1)  # per latent frame
    frames = decoded.shape[2]
    latent_of = (torch.arange(frames, device=decoded.device) + temporal - 1) // temporal  # latent 0: frame 0 alone
    target = torch.zeros_like(decoded[:1])
    for anchor in placed:
        first = 0 if anchor.start == 0 else temporal * (anchor.start - 1) + 1
        last = temporal * (anchor.start + anchor.latent_frames - 1)
        own = anchor.frames[-(last - first + 1) :].permute(1, 0, 2, 3)  # (3, F_anchor, H, W)
        target[0, :, first : last + 1] = own.to(decoded)
    pixel_weight = weight[latent_of].reshape(1, 1, frames, 1, 1)
    return pixel_weight * target + (1 - pixel_weight) * decoded


@dataclass
class CDGSLongVideoPipelineOutput(BaseOutput):
    """Output of :class:`CDGSLongVideoPipeline`.

    Attributes:
        frames: `batch_size * num_videos_per_prompt` videos, per prompt the best candidate first: a list of lists of
            PIL images, a numpy array `(N, F, H, W, 3)` in [0, 1], a tensor `(N, F, 3, H, W)`, or latents
            `(N, F_latent, C, H / 8, W / 8)`.
        scores: `(batch_size, num_videos_per_prompt)` final curvature scores (lower is better), or None.
        history: per-step search records when requested.
        window_evaluations: transformer window-evaluations per phase; a CFG pair counts once.
    """

    frames: list[list[PIL.Image.Image]] | np.ndarray | torch.Tensor
    scores: torch.Tensor | None
    history: list | None
    window_evaluations: dict[str, int]


def dynamic_guidance_scale(guidance_scale: float, step_index: int, num_steps: int) -> float:
    """CogVideoX's dynamic CFG, computed from the step's progress (diffusers mixes in the raw timestep, #9641)."""
    progress = step_index / num_steps
    return 1 + guidance_scale * (1 - math.cos(math.pi * progress**5.0)) / 2


class CDGSVideoMixin(CDGSPipelineMixin):
    """The long-video pipeline's defaults, checks and anchors (its body is its ``__call__``)."""

    _cdgs_methods = VIDEO_METHODS
    _cdgs_preset = "video"
    _cdgs_scheduler = "cogvideox-ddim"
    _cdgs_outputs = "num_videos_per_prompt"
    # the native clip in pixel frames, where the transformer's config does not give it (CogVideoX's sample_frames)
    _native_frames: int | None = None
    _channels_first_noise = False  # the parent draws `(B, C, F, h, w)` noise (see _initial_latents)
    _noise_dtype: torch.dtype | None = None  # the dtype the parent draws its noise in (None: the model's)

    # -- what a backbone changes (CogVideoX's by default) -----------------------------------------------------------
    # The body keeps latents as `(B, F, C, h, w)`, CogVideoX's layout; a backbone with another layout (Wan's
    # `(B, C, F, h, w)`) converts at its model call, its noise and its VAE.
    def _encode_clip(self, clip: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The VAE posterior's mode ``z`` `(1, C, F, h, w)` of ``clip`` as the latents the model sees (CogVideoX:
        times the image scaling factor, as its image-to-video pipeline does)."""
        return z * self.vae_scaling_factor_image

    def _decode_video(self, z: torch.Tensor) -> torch.Tensor:
        """`(B, F, C, h, w)` latents -> `(B, 3, F_px, H, W)` decoded frames in [-1, 1]."""
        return self.decode_latents(z.to(self.vae.dtype))

    def _latent_channels(self) -> int:
        return self.transformer.config.in_channels

    def _spatial_patch(self) -> int:
        """Latent px per token side of the transformer (tokens per window = frames x (h / p) x (w / p))."""
        patch = self.transformer.config.patch_size
        return int(patch[-1] if isinstance(patch, (list, tuple)) else patch)

    def _temporal_patch(self) -> int:
        """Latent frames per temporal patch of the transformer (windows are multiples of it; 1: any length)."""
        return int(self.transformer.config.patch_size_t or 1)

    def _default_size(self) -> tuple[int, int]:
        """The model's own frame size in px (height, width)."""
        cfg = self.transformer.config
        return cfg.sample_height * self.vae_scale_factor_spatial, cfg.sample_width * self.vae_scale_factor_spatial

    def _initial_latents(self, population: int, num_frames: int, args, dtype, device, generator, latents=None):
        """`(population, F, C, h, w)` starting noise for ``num_frames`` pixel frames (or the caller's ``latents``), as
        the parent draws it: CogVideoX's ``prepare_latents`` by default; with ``_channels_first_noise`` a parent's
        that draws `(B, C, F, h, w)` from ``prepare_latents(batch, C, height, width, frames, ...)`` (Wan's,
        HunyuanVideo 1.5's), in ``_noise_dtype`` where the parent fixes one."""
        if self._channels_first_noise:
            dtype = self._noise_dtype or dtype
            if latents is not None:
                return latents.to(device=device, dtype=dtype)
            noise = self.prepare_latents(
                population, self._latent_channels(), args.height, args.width, num_frames, dtype, device, generator
            )
            return noise.permute(0, 2, 1, 3, 4)
        noise_scale_for_parent(self.scheduler)
        return self.prepare_latents(
            population, self._latent_channels(), num_frames, args.height, args.width, dtype, device, generator, latents
        )

    def _video_anchors(self, args, latent_shape: tuple[int, ...], device, dtype):
        """The core's :class:`~cdgs_gen.Anchors` over the video's latent frames for ``video`` / ``image`` /
        ``keyframes`` (None without them): each encoded by the causal VAE (the posterior's mode, times the image
        scaling factor, as the parent's image-to-video pipeline does)."""
        from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion_img2img import retrieve_latents

        from cdgs_gen import Anchors

        placed = args.video_anchors  # validated and converted once, by the call's checks
        if not placed:
            return None
        _, f, c, h, w = latent_shape
        mask = torch.zeros(1, f, 1, 1, 1, dtype=torch.bool, device=device)
        values = torch.zeros(1, f, c, h, w, dtype=dtype, device=device)
        for anchor in placed:
            clip = anchor.frames.permute(1, 0, 2, 3)[None].to(self.vae.device, self.vae.dtype)  # (1, 3, F, H, W)
            z = self._encode_clip(clip, retrieve_latents(self.vae.encode(clip), sample_mode="argmax"))
            z = z.permute(0, 2, 1, 3, 4)[:, anchor.take]  # (1, F_taken, C, h, w)
            values[:, anchor.start : anchor.start + z.shape[1]] = z.to(device, dtype)
            mask[:, anchor.start : anchor.start + z.shape[1]] = True
        anchors = Anchors(mask=mask, values=values)
        return anchors.blended(args.blend_positions, dims=(1,)) if args.blend_positions else anchors

    def _check_streaming(self, args, batch: int, placed) -> None:
        """Streaming makes one video, chunk by chunk, from a batch prompt; each error names the argument."""
        if not callable(args.frame_sink):
            raise ValueError(
                f"`frame_sink` must be callable (it receives each chunk's frames), got {args.frame_sink!r}."
            )
        if batch * args.num_videos_per_prompt != 1:
            raise ValueError(
                f"streaming makes one video: one prompt and `num_videos_per_prompt`=1, got {batch} prompt(s) x "
                f"{args.num_videos_per_prompt}."
            )
        if args.prompt_layout != "batch":
            raise ValueError("`prompt_layout`='time' is not offered when streaming (each chunk is placed on its own).")
        if args.latents is not None:
            raise ValueError("`latents` cannot be given when streaming: each chunk draws its own noise.")
        if args.keyframes is not None:
            raise ValueError("`keyframes` are not offered when streaming; `video` / `image` are.")
        chunk = self._stream_chunk(args)
        window = args.window_frames
        if chunk <= window:
            raise ValueError(
                f"`stream_chunk_frames` must give more latent frames than one window ({window}), got {chunk}."
            )
        if placed and placed[0].take.stop >= chunk:
            name = "image" if args.image is not None else "video"
            raise ValueError(
                f"`{name}` fills {placed[0].take.stop} latent frames, not fewer than one stream chunk ({chunk}): pass "
                "a larger `stream_chunk_frames`."
            )

    def _stream_chunk(self, args) -> int:
        """Latent frames per stream chunk: ``stream_chunk_frames`` (pixel frames, 4k+1) or two windows."""
        if args.stream_chunk_frames is None:
            return 2 * args.window_frames
        frames, temporal = args.stream_chunk_frames, self.vae_scale_factor_temporal
        if not isinstance(frames, int) or frames < 1 or (frames - 1) % temporal:
            raise ValueError(f"`stream_chunk_frames` must be of the form {temporal}k+1 pixel frames, got {frames!r}.")
        return (frames - 1) // temporal + 1

    def _stream(self, args, run_chunk, decode, generator, device, dtype):
        """Generates the video in chunks of latent frames with flat memory, handing each chunk's final frames to
        ``args.frame_sink`` as soon as they are final.

        Chunk c covers latent frames [start, start + L) and holds the frames an earlier chunk finished in that range
        as anchors (at least the window overlap, ``window - stride``), so each chunk continues the last; only the
        newly finished latents' frames go out. The causal VAE decodes a chunk from its first latent, and the frames
        of the anchored latents are dropped (so each pixel frame is written once: 1 + 4 (F - 1) in all).
        ``run_chunk(noise, anchors, length)`` runs the search on one chunk and returns the core's result;
        ``decode(z)`` gives `(F, H, W, 3)` frames in [0, 1]. Returns the window evaluations per phase, summed."""
        from cdgs_gen import Anchors

        total = (args.num_frames - 1) // self.vae_scale_factor_temporal + 1
        chunk = self._stream_chunk(args)
        overlap = max(1, args.window_frames - args.stride)
        carried = None  # the finished latents a next chunk may hold: (1, <= chunk, C, h, w)
        finished, evaluations = 0, {}
        while finished < total:
            start = 0 if finished == 0 else max(0, min(finished - overlap, total - chunk))
            length = min(chunk, total - start)
            frames_px = (length - 1) * self.vae_scale_factor_temporal + 1
            noise = self._initial_latents(args.num_candidates, frames_px, args, dtype, device, generator)
            anchors = None
            held = finished - start
            if held > 0:
                mask = torch.zeros(1, length, 1, 1, 1, dtype=torch.bool, device=device)
                mask[:, :held] = True
                values = torch.zeros(1, length, *noise.shape[2:], dtype=dtype, device=device)
                values[:, :held] = carried[:, carried.shape[1] - held :]
                anchors = Anchors(mask=mask, values=values)
            else:  # the caller's video / image (if any) starts the first chunk
                anchors = self._video_anchors(args, (1, length, *noise.shape[2:]), device, dtype)
            result = run_chunk(noise, anchors, length)
            for phase, count in result.stats.by_phase.items():
                evaluations[phase] = evaluations.get(phase, 0) + count
            best = result.latents[:1].to(dtype)
            if self._decodes_here(args):
                frames = decode(best)  # (1 + 4 (length - 1), H, W, 3)
                drop = 0 if held <= 0 else 1 + self.vae_scale_factor_temporal * (held - 1)
                args.frame_sink(frames[drop:])
            carried = best if carried is None else torch.cat([carried, best[:, held:]], dim=1)[:, -chunk:]
            finished = start + length
            if getattr(self, "_interrupt", False):
                break
        return evaluations

    def native_latent_frames(self) -> int:
        """Latent frames of the model's native clip (13 for 49-frame models), a multiple of ``patch_size_t``."""
        frames = self._native_frames or self.transformer.config.sample_frames
        frames = (frames - 1) // self.vae_scale_factor_temporal + 1
        p_t = self._temporal_patch()
        return -(-frames // p_t) * p_t

    def _window_positions(self, args) -> int:
        """Latent positions in one window (frames x h x w, at the default size where the call gives none): the
        sequence length a patch-1 transformer sees, which a dynamically shifted schedule is shifted for."""
        s = self.vae_scale_factor_spatial
        default_height, default_width = self._default_size()
        window = args.window_frames if isinstance(args.window_frames, int) else self.native_latent_frames()
        return window * ((args.height or default_height) // s) * ((args.width or default_width) // s)

    def _cdgs_defaults(self, args) -> None:
        """The window is the native clip, the stride half of it (rounded up); height and width the model's."""
        default_height, default_width = self._default_size()
        args.height = args.height or default_height
        args.width = args.width or default_width
        if args.window_frames is None:
            args.window_frames = self.native_latent_frames()
            frames, temporal = args.num_frames, self.vae_scale_factor_temporal
            if isinstance(frames, int) and not isinstance(frames, bool) and frames >= 1:
                latent_frames = (frames - 1) // temporal + 1
                p_t = self._temporal_patch()
                shorter = latent_frames // p_t * p_t
                if (
                    1 <= shorter < args.window_frames
                ):  # a video shorter than the native clip: one window, as the parent
                    args.window_frames = shorter
        if args.stride is None and isinstance(args.window_frames, int):
            args.stride = -(-args.window_frames // 2)

    def _cdgs_num_windows(self, args) -> int | None:
        """Windows of the call's plan along the latent frames; None for a length the checks refuse."""
        temporal, frames = self.vae_scale_factor_temporal, args.num_frames
        window, stride = args.window_frames, args.stride
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (frames, window, stride)):
            return None
        latent_frames = (frames - 1) // temporal + 1
        if window > latent_frames or stride > window:
            return None
        return plan_windows(latent_frames, window, stride).num_windows

    def _check_cdgs(self, args) -> None:
        """4k+1 frames, windows that fit the video and the transformer's temporal patches, layout and weights."""
        temporal = self.vae_scale_factor_temporal
        num_frames = args.num_frames
        if not isinstance(num_frames, int) or isinstance(num_frames, bool) or num_frames < 1:
            raise ValueError(
                f"`num_frames` must be an int of the form {temporal}k+1 (e.g. 49, 97, 349), got {num_frames!r}."
            )
        if (num_frames - 1) % temporal:  # as the parent: (num_frames - 1) // temporal + 1 latent frames, decoded
            logger.warning(
                f"`num_frames` - 1 should be divisible by {temporal}: {num_frames} gives "
                f"{(num_frames - 1) // temporal + 1} latent frames, decoded as the parent decodes them."
            )
        latent_frames = (num_frames - 1) // temporal + 1
        window = args.window_frames
        if not isinstance(window, int) or window < 1 or window > latent_frames:
            raise ValueError(
                f"`window_frames` must be an int in [1, {latent_frames}] latent frames (num_frames={num_frames} "
                f"gives {latent_frames}), got {window!r}."
            )
        p_t = self._temporal_patch()
        if window % p_t:
            raise ValueError(
                f"`window_frames` must be a multiple of the transformer's patch_size_t={p_t}, got {window}."
            )
        if not isinstance(args.stride, int) or not 1 <= args.stride <= window:
            raise ValueError(
                f"`stride` must be an int in [1, window_frames={window}] latent frames, got {args.stride!r}."
            )
        self._check_batching_and_layout(args, VIDEO_PROMPT_LAYOUTS, "is a prompt schedule along one video")
        w = args.first_latent_weight
        if not isinstance(w, (int, float)) or not 0 < w <= 1:
            raise ValueError(f"`first_latent_weight` must be in (0, 1], got {w!r}.")
        batch = prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "time")
        f = self.vae_scale_factor_spatial
        channels = self._latent_channels()
        self._check_latents(
            args, (batch * args.num_candidates, latent_frames, channels, args.height // f, args.width // f)
        )
        if args.frame_sink is None and args.stream_chunk_frames is not None:
            raise ValueError("`stream_chunk_frames` only applies when streaming: pass a `frame_sink` too.")
        if type(self.scheduler).__name__ not in VIDEO_SCHEDULERS:
            raise ValueError(
                f"`scheduler` {type(self.scheduler).__name__} is not supported for long videos; supported: "
                f"{', '.join(VIDEO_SCHEDULERS)}."
            )

    def _prepare_cdgs(self, args) -> dict:
        """The population (prompts x candidates) and the placed anchors (clip, image, keyframes), converted once:
        a bad anchor, or one streaming cannot hold, is refused here, still before any model work."""
        batch = prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "time")
        anchors = place_video_anchors(
            args.video,
            args.image,
            args.keyframes,
            args.num_frames,
            args.height,
            args.width,
            self.vae_scale_factor_temporal,
        )
        if args.frame_sink is not None:
            self._check_streaming(args, batch, anchors)
            if getattr(args, "anchor_blend", 0):  # the anchored frames are not streamed: nothing would show a blend
                raise ValueError("`anchor_blend` does not apply when streaming (`frame_sink`): leave it 0.")
        extents = [anchor.latent_frames for anchor in anchors]
        return {"population": batch * args.num_candidates, "video_anchors": anchors, "anchor_extents": extents}

    def _anchor_blend_unit(self) -> tuple[int, str]:
        return self.vae_scale_factor_temporal, "frames"

    def _start_video(self, args):
        """The parent's call state; returns the execution device (what every long-video ``__call__`` does once its
        arguments are checked)."""
        self._start_call_state(args)
        return self._execution_device

    def _generate_video(
        self,
        args,
        config: CDGSConfig,
        cond,
        uncond,
        model_call,
        scale_at=None,
        step_scale=None,
        cfg_scale: float | None = None,
    ):
        """Denoise (the core's search over the latent frames) and decode, once the prompts are encoded: ``cond`` /
        ``uncond`` are the prompt embeddings of the two CFG branches, or dicts of per-prompt tensors named as the model
        call reads them (``uncond`` None without CFG);
        ``model_call(model_input, t, row_tensors)`` the pipeline's transformer call on `(N, F, C, h, w)` window rows;
        ``scale_at(t)`` a CFG scale by level (None: the pipeline's ``guidance_scale``) and ``step_scale(i)`` the
        scale a step-end callback is shown; ``cfg_scale`` the scores' CFG weight where the family's guidance is not
        its ``guidance_scale`` argument (HunyuanVideo 1.5's guider)."""
        window, stride = args.window_frames, args.stride
        num_frames, num_candidates = args.num_frames, args.num_candidates
        num_inference_steps, max_batch_windows = args.num_inference_steps, args.max_batch_windows
        first_latent_weight, frame_sink = args.first_latent_weight, args.frame_sink
        vae_tiling_decode, latents, output_type = args.vae_tiling_decode, args.latents, args.output_type
        return_dict, batch_size = (
            args.return_dict,
            prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "time"),
        )
        time_layout, do_cfg = args.prompt_layout == "time", uncond is not None
        device = self._execution_device
        generator = candidate_generators(args.generator, batch_size, args.num_videos_per_prompt, num_candidates)
        self._set_schedule(self.scheduler, num_inference_steps, args, device)
        self._num_timesteps = len(self.scheduler.timesteps)
        latent_frames = (num_frames - 1) // self.vae_scale_factor_temporal + 1

        def first_latent_rule(any_plan):
            weights = torch.ones(any_plan.num_windows, any_plan.window, dtype=torch.float64)
            weights[[m for m, s in enumerate(any_plan.starts) if s > 0], 0] = first_latent_weight
            return weights

        def compositor_for(length: int) -> WindowCompositor:
            return WindowCompositor(
                {1: plan_windows(length, window, stride)},
                max_batch=max_batch_windows,
                window_weights={1: first_latent_rule} if first_latent_weight < 1 else None,
            )

        # the prompt embeddings, or a dict of per-prompt tensors (LTX adds its attention mask)
        positive = cond if isinstance(cond, dict) else {"prompt_embeds": cond}
        negative = uncond if isinstance(uncond, dict) or uncond is None else {"prompt_embeds": uncond}
        dtype = positive["prompt_embeds"].dtype
        conditioning = RowConditioning(
            positive,
            negative if do_cfg else None,
            num_candidates,
            placement=(window, latent_frames) if time_layout else None,
        )

        predictors = self._predictors(
            args, conditioning, model_call, use_cfg=do_cfg, scale_at=scale_at, score_scale=cfg_scale
        )
        callback_names = {"prompt_embeds": "prompt_embeds", "negative_prompt_embeds": "prompt_embeds"}

        def run(noise, anchors, length):
            return self._run_search(
                args,
                config,
                predictors,
                noise,
                compositor_for(length),
                conditioning,
                callback_names,
                generator,
                anchors=anchors,
                step_scale=step_scale,
            )

        if frame_sink is not None:

            def decode(z):
                decoded = self._decode_video(z)
                return self.video_processor.postprocess_video(video=decoded, output_type="np")[0]

            with vae_tiling(self.vae, vae_tiling_decode):
                evaluations = self._stream(args, run, decode, generator, device, dtype)
            self._current_timestep = None
            self.maybe_free_model_hooks()
            output = CDGSLongVideoPipelineOutput(
                frames=None, scores=None, history=None, window_evaluations=evaluations
            )
            return output if return_dict else (None,)
        population = batch_size * num_candidates
        latents = self._initial_latents(population, num_frames, args, dtype, device, generator, latents)
        anchors = self._video_anchors(args, latents.shape, device, latents.dtype)
        result = run(latents, anchors, latent_frames)
        self._current_timestep = None
        final = result.latents.to(dtype)
        if output_type == "latent":
            frames = final
        elif not self._decodes_here(args):
            frames = None
        else:
            # one video at a time: never hold every decoded candidate at once
            videos = []
            with vae_tiling(self.vae, vae_tiling_decode):
                for k in range(final.shape[0]):
                    decoded = self._decode_video(final[k : k + 1])
                    if anchors is not None:
                        decoded = paste_frames(decoded, args.video_anchors, anchors, self.vae_scale_factor_temporal)
                    videos.append(self.video_processor.postprocess_video(video=decoded, output_type=output_type))
            if output_type == "pil":
                frames = [v[0] for v in videos]
            elif output_type == "np":
                frames = np.concatenate(videos)
            else:
                frames = torch.cat(videos)
        self.maybe_free_model_hooks()
        if not return_dict:  # as CogVideoXPipeline: a one-element tuple; the scores stay on the output object
            return (frames,)
        return CDGSLongVideoPipelineOutput(
            frames=frames,
            scores=result.scores,
            history=result.history,
            window_evaluations=dict(result.stats.by_phase),
        )
