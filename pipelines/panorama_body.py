"""The panorama body both panorama pipelines run (:class:`CDGSPanoramaMixin`): windows over the latent, the UNet
call per window row, images placed in the panorama as anchors, the wrapped and tiled decode."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import PIL.Image
import torch
from diffusers.utils import BaseOutput

from cdgs_gen import (
    CDGSConfig,
    WindowCompositor,
    check_scheduler_supported,
    plan_windows,
)
from cdgs_gen.config import METHODS_BY_KIND
from cdgs_gen.pipelines.call import CDGSPipelineMixin, candidate_generators, noise_scale_for_parent
from cdgs_gen.pipelines.conditioning import RowConditioning, prompt_batch_size

PANORAMA_METHODS = METHODS_BY_KIND["panorama"]


PROMPT_LAYOUTS = ("batch", "width")


DECODE_MODES = ("auto", "full", "tiled")


# SyncDiffusion's README-recommended settings (REFERENCES.md): w0 = 20, decay 0.95, 10 sync steps, stride 16.
SYNC_DEFAULTS = {"sync_weight": 20.0, "sync_decay": 0.95, "sync_steps": 10}


@dataclass
class CDGSPanoramaPipelineOutput(BaseOutput):
    """Output of the CDGS panorama pipelines.

    Attributes:
        images: `batch_size * num_images_per_prompt` panoramas (PIL images, numpy `(N, H, W, 3)` in [0, 1], a
            `(N, 3, H, W)` tensor in [0, 1], or latents), per prompt the best candidate first.
        scores: `(batch_size, num_images_per_prompt)` final curvature scores (lower is better), or None when the
            population was not ranked (one candidate per output).
        nsfw_content_detected: per image, as in ``StableDiffusionPipelineOutput`` (None without a safety checker).
        history: per-step search records (resample count, candidate scores, survivors) when requested.
        window_evaluations: UNet window-evaluations per phase (sample / prune / final / sync); a CFG pair counts once.
    """

    images: list[PIL.Image.Image] | np.ndarray | torch.Tensor
    scores: torch.Tensor | None
    nsfw_content_detected: list[bool] | None
    history: list | None
    window_evaluations: dict[str, int]


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def default_stride(window: int) -> int:
    """Two-fold overlap (stride = window / 2, merge weight 0.5), the paper's composition: at 512x4608 with 64-px
    latent windows that is 17 windows, against MultiDiffusion's 65 at stride 8 (see the README's geometry table)."""
    return max(1, window // 2)


def default_window_size(unet) -> int:
    size = unet.config.sample_size
    return size if isinstance(size, int) else int(size[-1])


def panorama_compositor(
    latent_height: int, latent_width: int, window: int, stride: int, circular: bool, max_batch: int | None
) -> WindowCompositor:
    """Windows along the width (wrapped when circular); tall panoramas also get windows down the height."""
    plans = {3: plan_windows(latent_width, window, stride, circular=circular)}
    if latent_height > window:
        plans[2] = plan_windows(latent_height, window, stride)
    return WindowCompositor(plans, max_batch=max_batch)


def _can_tile(vae) -> bool:
    """Whether the VAE has diffusers' tiled decoding (AsymmetricAutoencoderKL and the consistency decoder do not)."""
    return hasattr(vae, "use_tiling")


@contextlib.contextmanager
def vae_tiling(vae, enabled: bool):
    """Temporarily switches the VAE's tiled decoding on (restoring the caller's setting afterwards); a VAE without
    tiled decoding decodes whole, as on the parent."""
    before = getattr(vae, "use_tiling", False)
    enabled = enabled and _can_tile(vae)
    if enabled and not before:
        vae.enable_tiling()
    try:
        yield
    finally:
        if enabled and not before:
            vae.disable_tiling()


def decode_panorama(
    decode: Callable, vae, latents: torch.Tensor, circular: bool, window: int, decode_mode: str, vae_scale_factor: int
) -> torch.Tensor:
    """Decodes a wide latent without running out of memory; with circular padding the seam is wrapped.

    ``decode_mode="tiled"`` (or ``"auto"`` for latents wider than two windows) uses the VAE's own tiled decode,
    whose tiles are blended over their overlaps. For 360-degree panoramas the latent is padded with its own far
    columns before decoding and the padding cropped after, so the decoder sees the wrap-around neighbourhood.
    """
    tiled = decode_mode == "tiled" or (decode_mode == "auto" and latents.shape[-1] > 2 * window)
    pad = min(max(window // 4, 1), latents.shape[-1]) if circular else 0
    if pad:
        latents = torch.cat([latents[..., -pad:], latents, latents[..., :pad]], dim=-1)
    with vae_tiling(vae, tiled):
        image = decode(latents)
    if pad:
        crop = pad * vae_scale_factor
        image = image[..., crop:-crop]
    return image


IMAGE_POSITIONS = ("left", "center", "right")


def image_pixels(image, name: str = "image") -> torch.Tensor:
    """One image (PIL, `(H, W, 3)` array or `(3, H, W)` / `(1, 3, H, W)` tensor; arrays and tensors in [0, 1], uint8
    arrays in 0..255) -> `(1, 3, H, W)` float in [-1, 1], at its own size (never resized)."""
    if isinstance(image, PIL.Image.Image):
        array = np.asarray(image.convert("RGB"), dtype=np.float32) / 255
        pixels = torch.from_numpy(array.copy()).permute(2, 0, 1)[None]
    elif isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[-1] == 3:
        array = image.astype(np.float32) / (255 if image.dtype == np.uint8 else 1)
        pixels = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
    elif isinstance(image, torch.Tensor) and image.ndim in (3, 4) and image.shape[-3] == 3:
        pixels = (image if image.ndim == 4 else image[None]).float()
        if pixels.shape[0] != 1:
            raise ValueError(f"`{name}` must be one image per entry, got a tensor batch of {pixels.shape[0]}.")
    else:
        described = tuple(image.shape) if hasattr(image, "shape") else type(image).__name__
        raise ValueError(f"`{name}` must be a PIL image, an (H, W, 3) array or a (3, H, W) tensor, got {described}.")
    low, high = float(pixels.min()), float(pixels.max())
    if not (math.isfinite(low) and math.isfinite(high)) or low < -1e-3 or high > 1 + 1e-3:
        raise ValueError(f"`{name}` values must lie in [0, 1] (or 0..255 for uint8), got [{low:.3f}, {high:.3f}].")
    return pixels * 2 - 1


def vae_encode(vae, pixels: torch.Tensor) -> torch.Tensor:
    """`(N, 3, H, W)` pixels in [-1, 1] -> the latents the UNet sees: the posterior's mode, scaled (and, for VAEs with
    ``latents_mean`` / ``latents_std``, normalised; with a ``shift_factor``, shifted) exactly as the pipelines' decode
    undoes it."""
    from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion_img2img import retrieve_latents

    cfg = vae.config
    one_frame = hasattr(cfg, "temperal_downsample")  # a video VAE (Qwen-Image's, Wan's) encodes the image as 1 frame
    pixels = pixels.to(vae.device, vae.dtype)
    z = retrieve_latents(vae.encode(pixels.unsqueeze(2) if one_frame else pixels), sample_mode="argmax")
    z = z[:, :, 0] if one_frame else z
    mean, std = getattr(cfg, "latents_mean", None), getattr(cfg, "latents_std", None)
    if mean is not None and std is not None:
        m = torch.tensor(mean).view(1, -1, 1, 1).to(z)
        s = torch.tensor(std).view(1, -1, 1, 1).to(z)
        return (z - m) * getattr(cfg, "scaling_factor", 1.0) / s  # the video VAEs have no scaling factor
    shift = getattr(cfg, "shift_factor", None)  # FLUX / SD3: decode is z / scaling + shift
    if shift is not None:
        return (z - shift) * cfg.scaling_factor
    return z * cfg.scaling_factor


@dataclass
class PlacedImage:
    """An image to keep in a panorama: `(1, 3, h, w)` pixels in [-1, 1] and its top-left corner in pixels."""

    pixels: torch.Tensor
    top: int
    left: int

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.pixels.shape[-2:])


def place_images(image, image_position, height: int, width: int, factor: int) -> list[PlacedImage]:
    """Validates ``image`` / ``image_position`` against a ``height`` x ``width`` panorama on a latent grid of
    ``factor`` px; each error names the argument. An image lower than the panorama is centred vertically (on the
    grid); ``image_position`` is the left edge in px (a multiple of ``factor``) or ``"left"`` / ``"center"`` /
    ``"right"``, one per image (None: ``"left"`` for a single image)."""
    if image is None:
        if image_position is not None:
            raise ValueError(f"`image_position` {image_position!r} was given without an `image`.")
        return []
    images = list(image) if isinstance(image, (list, tuple)) else [image]
    if not images:
        raise ValueError("`image` is an empty list; pass None for no image.")
    if image_position is None:
        if len(images) > 1:
            raise ValueError(f"`image_position` is needed for {len(images)} images: one position per image.")
        positions = ["left"]
    else:
        positions = list(image_position) if isinstance(image_position, (list, tuple)) else [image_position]
    if len(positions) != len(images):
        raise ValueError(
            f"`image_position` must give one position per image ({len(images)}), got {len(positions)}: {positions!r}."
        )
    placed = []
    for k, (img, pos) in enumerate(zip(images, positions)):
        name = "image" if len(images) == 1 else f"image[{k}]"
        pixels = image_pixels(img, name)
        h, w = pixels.shape[-2:]
        if h % factor or w % factor:
            raise ValueError(
                f"`{name}` is {h}x{w} px, not on the latent grid: both sides must be multiples of {factor}."
            )
        if h > height:
            raise ValueError(f"`{name}` is {h} px high, taller than the panorama (height={height}).")
        if w > width:
            raise ValueError(f"`{name}` is {w} px wide, wider than the panorama (width={width}).")
        if isinstance(pos, str):
            if pos not in IMAGE_POSITIONS:
                raise ValueError(f"`image_position` {pos!r} must be an int (px) or one of {IMAGE_POSITIONS}.")
            left = {"left": 0, "center": (width - w) // 2 // factor * factor, "right": width - w}[pos]
        elif isinstance(pos, (int, np.integer)) and not isinstance(pos, bool):
            left = int(pos)
            if left % factor or not 0 <= left <= width - w:
                raise ValueError(
                    f"`image_position` {left} px for `{name}` ({w} px wide) must be a multiple of {factor} in "
                    f"[0, {width - w}] (the image inside the panorama width {width})."
                )
        else:
            raise ValueError(f"`image_position` {pos!r} must be an int (px) or one of {IMAGE_POSITIONS}.")
        placed.append(PlacedImage(pixels, (height - h) // 2 // factor * factor, left))
    spans = sorted((p.left, p.left + p.size[1], k) for k, p in enumerate(placed))
    for (a0, a1, i), (b0, b1, j) in zip(spans, spans[1:]):
        if b0 < a1:
            raise ValueError(
                f"`image_position`: image {i} (px {a0}..{a1}) and image {j} (px {b0}..{b1}) overlap; images must not."
            )
    return placed


def image_anchors(vae, placed: list[PlacedImage], latent_shape: tuple[int, ...], factor: int, device, dtype):
    """The core's :class:`~cdgs_gen.Anchors` holding each placed image's latents: `(1, 1, h, w)` mask and `(1, C,
    h, w)` values over the panorama's latent (every prompt and candidate keeps the same images)."""
    from cdgs_gen import Anchors

    _, c, lh, lw = latent_shape
    mask = torch.zeros(1, 1, lh, lw, dtype=torch.bool, device=device)
    values = torch.zeros(1, c, lh, lw, dtype=dtype, device=device)
    for image in placed:
        z = vae_encode(vae, image.pixels)
        top, left = image.top // factor, image.left // factor
        rows, cols = z.shape[-2:]
        values[..., top : top + rows, left : left + cols] = z.to(device, dtype)
        mask[..., top : top + rows, left : left + cols] = True
    return Anchors(mask=mask, values=values)


def paste_images(decoded: torch.Tensor, placed: list[PlacedImage], anchors, factor: int) -> torch.Tensor:
    """The decoded panorama `(N, 3, H, W)` in [-1, 1] with each placed image's own pixels where it is held exactly
    (the VAE's round trip is not the user's photo), and over a blend the image's pixels mixed in by the share of
    the levels each latent position was held for (``anchors.release``): the returned border is the blend's."""
    target = torch.zeros_like(decoded[:1])
    for image in placed:
        h, w = image.size
        target[..., image.top : image.top + h, image.left : image.left + w] = image.pixels.to(decoded)
    weight = anchors.held_share.to(decoded)
    weight = torch.nn.functional.interpolate(weight, scale_factor=factor, mode="nearest")  # one latent px: factor^2 px
    return weight * target + (1 - weight) * decoded


class CDGSPanoramaMixin(CDGSPipelineMixin):
    """The panorama body both panorama pipelines run: their ``__call__`` encodes the prompts (each its own way) and
    hands the per-row conditioning, the UNet's extra keywords and the VAE decode to :meth:`_generate_panorama`."""

    _cdgs_methods = PANORAMA_METHODS
    _cdgs_preset = "panorama"
    _cdgs_scheduler = "ddim"  # e.g. for the PNDM that SD 1.x / 2.x checkpoints ship
    _cdgs_outputs = "num_images_per_prompt"
    # windows (and the panorama's latent height) are multiples of this many latent px: 2 where the transformer packs
    # 2 x 2 latent patches into one token (FLUX)
    _latent_multiple = 1
    # ``return_dict=False`` gives the parent's tuple: ``(images, nsfw_content_detected)`` for SD / SDXL
    _tuple_has_nsfw = True
    # the parent's other prompt arguments (each text encoder's own), placed as ``prompt`` is under a width layout
    _secondary_prompts: tuple[str, ...] = ()

    # -- what a backbone changes (the SD / SDXL UNet's by default) ------------------------------------------------
    def _window_model(self):
        """The window denoiser: the UNet, or the transformer of a transformer backbone."""
        return self.unet

    def _default_window(self) -> int:
        """The window in latent px when the call gives none: the model's own image size."""
        return default_window_size(self.unet)

    def _latent_channels(self) -> int:
        return self.unet.config.in_channels

    def _initial_latents(self, args, population: int, dtype, device, generator) -> torch.Tensor:
        """`(population, C, H / f, W / f)` starting noise (or the caller's ``latents``), as the parent draws it."""
        noise_scale_for_parent(self.scheduler)
        return self.prepare_latents(
            population,
            self._latent_channels(),
            args.height,
            args.width,
            dtype,
            device,
            generator,
            args.latents,
        )

    def _returned_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """What ``output_type="latent"`` returns: the panorama latent (FLUX.2's parent returns it de-normalised)."""
        return latents

    def _cdgs_defaults(self, args) -> None:
        """The window is the model's own size, the stride half of it; height and width default to one window, the
        parent's default image (as on the parent: a panorama is asked for by its width)."""
        self._round_size_as_the_parent(args)
        if args.window_size is None:
            args.window_size = self._default_window()
            latent_width = args.width // self.vae_scale_factor if _positive_int(args.width) else None
            m = self._latent_multiple
            if latent_width is not None and m <= latent_width < args.window_size:
                # an image narrower than the model's window is one window across it, as the parent makes it
                args.window_size = latent_width // m * m
        if args.stride is None and isinstance(args.window_size, int):
            args.stride = default_stride(args.window_size)
        if args.height is None and isinstance(args.window_size, int):
            args.height = args.window_size * self.vae_scale_factor
        if args.width is None and isinstance(args.window_size, int):
            args.width = args.window_size * self.vae_scale_factor

    def _round_size_as_the_parent(self, args) -> None:
        """Where the parent rounds a height or width down to its latent grid with a warning (FLUX), so does this
        pipeline (the others refuse such a size, as their parents do)."""

    def _cdgs_num_windows(self, args) -> int | None:
        """Windows of the call's plan (across, and down a tall panorama); None for a geometry the checks refuse."""
        f, window, stride = self.vae_scale_factor, args.window_size, args.stride
        sizes = (args.height, args.width, window, stride)
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in sizes) or stride > window:
            return None
        if window > args.width // f:
            return None
        plan = panorama_compositor(args.height // f, args.width // f, window, stride, args.circular_padding, None)
        return plan.num_windows

    def _check_cdgs(self, args) -> None:
        """The checks both panorama pipelines add to their parent's; each error names the argument and what is
        allowed (the search knobs are checked once, by :class:`CDGSConfig`)."""
        for name in self._secondary_prompts:
            other, prompt = getattr(args, name), args.prompt
            placed = isinstance(other, list) and isinstance(prompt, list) and len(other) == len(prompt)
            if args.prompt_layout == "width" and other is not None and not placed:
                raise ValueError(f"with `prompt_layout='width'`, `{name}` must be None or a list as long as `prompt`.")
        negatives = (
            getattr(args, "negative_ip_adapter_image", None),
            getattr(args, "negative_ip_adapter_image_embeds", None),
        )
        refuse_ip_adapter(
            self._window_model(),
            getattr(args, "ip_adapter_image", None),  # the families whose parent has no IP adapter have neither
            getattr(args, "ip_adapter_image_embeds", None),
            *negatives,
        )
        grid = self.vae_scale_factor * self._latent_multiple
        what = "the VAE scale factor" if self._latent_multiple == 1 else "the VAE scale factor x the patch size"
        for name in ("height", "width"):
            value = getattr(args, name)
            if not isinstance(value, int) or value <= 0 or value % grid:
                raise ValueError(f"`{name}` must be a positive multiple of {what} {grid}, got {value!r}.")
        window, stride = args.window_size, args.stride
        if not isinstance(window, int) or window < 1 or window % self._latent_multiple:
            multiple = "" if self._latent_multiple == 1 else f", a multiple of {self._latent_multiple}"
            raise ValueError(f"`window_size` must be a positive int (latent pixels{multiple}), got {window!r}.")
        latent_width = args.width // self.vae_scale_factor
        if window > latent_width:
            raise ValueError(
                f"`window_size` {window} latent px is wider than the panorama ({latent_width} latent px = "
                f"width {args.width} / {self.vae_scale_factor}); pass a smaller window_size or a larger width."
            )
        if not isinstance(stride, int) or not 1 <= stride <= window:
            raise ValueError(f"`stride` must be an int in [1, window_size={window}] latent px, got {stride!r}.")
        self._check_batching_and_layout(
            args, PROMPT_LAYOUTS, "places a list of prompts left to right along one panorama"
        )
        rescale = getattr(args, "guidance_rescale", 0.0)  # SD / SDXL's; the flow pipelines have none
        if not isinstance(rescale, (int, float)) or not 0 <= rescale <= 1:
            raise ValueError(f"`guidance_rescale` must be in [0, 1], got {rescale!r}.")
        if args.decode_mode not in DECODE_MODES:
            raise ValueError(f"`decode_mode` must be one of {DECODE_MODES}, got {args.decode_mode!r}.")
        if args.decode_mode == "tiled" and not _can_tile(self.vae):
            raise ValueError(
                f"`decode_mode` 'tiled' needs a VAE with tiled decoding; {type(self.vae).__name__} has none: use "
                "'auto' or 'full'."
            )
        if "syncdiffusion" in self._cdgs_methods:
            self._check_sync(args)
        check_scheduler_supported(self.scheduler)
        batch = prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "width")
        channels = self._latent_channels()
        f = self.vae_scale_factor
        self._check_latents(args, (batch * args.num_candidates, channels, args.height // f, args.width // f))

    @staticmethod
    def _check_sync(args) -> None:
        """SyncDiffusion's settings (the pipelines that offer it)."""
        if not isinstance(args.sync_weight, (int, float)) or not (
            math.isfinite(args.sync_weight) and args.sync_weight >= 0
        ):
            raise ValueError(f"`sync_weight` must be a number >= 0, got {args.sync_weight!r}.")
        if not isinstance(args.sync_decay, (int, float)) or not 0 < args.sync_decay <= 1:
            raise ValueError(f"`sync_decay` must be in (0, 1], got {args.sync_decay!r}.")
        if not isinstance(args.sync_steps, int) or args.sync_steps < 0:
            raise ValueError(f"`sync_steps` must be an int >= 0, got {args.sync_steps!r}.")

    def _prepare_cdgs(self, args) -> dict:
        """The population (prompts x candidates) and the placed images (pixels and corners), converted once: a bad
        image or position is refused here, still before any model work."""
        batch = prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "width")
        # FLUX.2's `image` is its parent's reference images, refused in its check_inputs: it has no image_position
        position = getattr(args, "image_position", None)
        factor = self.vae_scale_factor
        placed = place_images(args.image, position, args.height, args.width, factor)
        # an image's extent across its borders: its width, and its height too when it is lower than the panorama
        extents = [min(w, h if h < args.height else w) // factor for h, w in (image.size for image in placed)]
        return {"population": batch * args.num_candidates, "placed_images": placed, "anchor_extents": extents}

    def _anchor_blend_unit(self) -> tuple[int, str]:
        return self.vae_scale_factor, "px"

    def _start_panorama(self, args) -> int:
        """The parent's call state (guidance, rescale, clip skip, attention kwargs) and the prompt batch size."""
        self._start_call_state(args)
        self._guidance_rescale = getattr(args, "guidance_rescale", 0.0)
        self._clip_skip = getattr(args, "clip_skip", None)
        self._cross_attention_kwargs = getattr(args, "cross_attention_kwargs", None)
        self._denoising_end = None  # SDXL's; not offered (every window denoises to the end)
        return prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "width")

    def _placement(self, args):
        """Where placed prompts sit for ``prompt_layout="width"`` (None for a batch of prompts)."""
        return (args.window_size, args.width // self.vae_scale_factor) if args.prompt_layout == "width" else None

    def _generate_panorama(
        self,
        args,
        config: CDGSConfig,
        batch_size: int,
        conditioning: RowConditioning,
        model_call: Callable,
        decode: Callable[[torch.Tensor], torch.Tensor],
        latent_dtype: torch.dtype,
        callback_names: dict[str, str] | None = None,
        use_cfg: bool | None = None,
        cfg_scale: float | None = None,
        scale_at: Callable | None = None,
    ):
        """Denoise (the core's search over the panorama's windows) and decode, once the prompts are encoded.
        ``model_call(model_input, t, row_tensors)`` is the pipeline's UNet call on a batch of window rows (each
        pipeline passes its own conditioning by name), ``decode`` its VAE decode. ``use_cfg`` / ``cfg_scale`` fix
        classifier-free guidance for the call (FLUX's true CFG) instead of the parent's ``do_classifier_free_guidance``
        and ``guidance_scale`` (which FLUX spends on its guidance embedding); ``scale_at(t)`` is the sampling scale by
        level where the family's guidance is not the parent's ``guidance_scale`` as it stands (Z-Image's ``s + 1``).
        ``callback_names``: a step-end callback's names for the row tensors (default ``prompt_embeds`` only)."""
        callback_names = callback_names or {"prompt_embeds": "prompt_embeds"}
        device = self._execution_device
        self._set_schedule(self.scheduler, args.num_inference_steps, args, device)
        self._num_timesteps = len(self.scheduler.timesteps)
        generator = candidate_generators(args.generator, batch_size, args.num_images_per_prompt, args.num_candidates)
        latents = self._initial_latents(args, batch_size * args.num_candidates, latent_dtype, device, generator)
        window = args.window_size
        compositor = panorama_compositor(
            latents.shape[-2], latents.shape[-1], window, args.stride, args.circular_padding, args.max_batch_windows
        )
        anchors = None
        if args.placed_images:
            anchors = image_anchors(
                self.vae, args.placed_images, latents.shape, self.vae_scale_factor, device, latents.dtype
            )
            if args.blend_positions:
                wraps = (-1,) if args.circular_padding else ()
                anchors = anchors.blended(args.blend_positions, dims=(-2, -1), circular=wraps)

        if scale_at is None and cfg_scale is not None:
            scale_at = lambda t: cfg_scale  # noqa: E731
        predictors = self._predictors(args, conditioning, model_call, use_cfg, scale_at, score_scale=cfg_scale)
        guidance = None
        if args.method == "syncdiffusion":
            from cdgs_gen.pipelines.syncdiffusion import syncdiffusion_guidance

            guidance = syncdiffusion_guidance(self, args, predictors[0], compositor, decode)
        result = self._run_search(
            args, config, predictors, latents, compositor, conditioning, callback_names, generator, guidance, anchors
        )
        self._current_timestep = None  # as the parents, once the loop is done
        has_nsfw = None
        if args.output_type == "latent":
            image = self._returned_latents(result.latents)
        elif not self._decodes_here(args):
            image = None
        else:
            with torch.no_grad():
                image = decode_panorama(
                    decode,
                    self.vae,
                    result.latents,
                    args.circular_padding,
                    window,
                    args.decode_mode,
                    self.vae_scale_factor,
                )
            if anchors is not None:
                image = paste_images(image, args.placed_images, anchors, self.vae_scale_factor)
            if getattr(self, "safety_checker", None) is not None:
                image, has_nsfw = self.run_safety_checker(image, device, latent_dtype)
            if getattr(self, "watermark", None) is not None:  # SDXL's invisible watermark, when installed
                image = self.watermark.apply_watermark(image)
            do_denormalize = [True] * image.shape[0] if has_nsfw is None else [not n for n in has_nsfw]
            image = self.image_processor.postprocess(
                image, output_type=args.output_type, do_denormalize=do_denormalize
            )
        self.maybe_free_model_hooks()
        if not args.return_dict:  # as the parents; the scores stay on the output object
            return (image, has_nsfw) if self._tuple_has_nsfw else (image,)
        return CDGSPanoramaPipelineOutput(
            images=image,
            scores=result.scores,
            nsfw_content_detected=has_nsfw,
            history=result.history,
            # the search counts its own run; SyncDiffusion's guidance counts its gradient passes on ``compositor``
            window_evaluations={**result.stats.by_phase, **compositor.stats.by_phase},
        )


def refuse_ip_adapter(unet, ip_adapter_image, ip_adapter_image_embeds, *negatives) -> None:
    """IP-Adapter is not offered per window yet: an image (or its embeds, FLUX's negative ones included) passed, or
    an adapter loaded into the UNet, is a clear error instead of a crash inside the UNet."""
    if ip_adapter_image is not None or ip_adapter_image_embeds is not None or any(n is not None for n in negatives):
        raise ValueError(
            "`ip_adapter_image` / `ip_adapter_image_embeds` (and their `negative_` forms) are not supported by the "
            "CDGS panorama pipelines (each window would need its own image conditioning); pass None."
        )
    if getattr(unet.config, "encoder_hid_dim_type", None) == "ip_image_proj":
        raise ValueError(
            "an IP-Adapter is loaded into the UNet, which the CDGS panorama pipelines do not support; call "
            "`pipe.unload_ip_adapter()` first."
        )
