"""What the flow-matching panorama pipelines (FLUX.1, SD3 / 3.5) share on top of the panorama body.

Both run a transformer over ``p x p`` latent patches (FLUX packs 2 x 2 latent pixels per token, SD3 patchifies with
``patch_size`` 2), so windows are multiples of ``p`` latent px; both sample with ``FlowMatchEulerDiscreteScheduler``,
whose dynamic shift (``use_dynamic_shifting``, FLUX.1-dev) depends on the image's token count. The model is only
ever asked about one window, so the shift is computed for one window's token count: the panorama's would shift the
schedule for a sequence no model call sees. Both decode ``z / scaling_factor + shift_factor`` and return ``(images,)``
when ``return_dict=False``.
"""

from __future__ import annotations

import numpy as np
import torch
from diffusers.pipelines.flux.pipeline_flux import calculate_shift, retrieve_timesteps
from diffusers.utils import logging
from diffusers.utils.torch_utils import randn_tensor

from cdgs_gen.pipelines.panorama_body import PANORAMA_METHODS, CDGSPanoramaMixin

logger = logging.get_logger(__name__)

# SyncDiffusion back-propagates an LPIPS loss through the SD VAE's decode; not offered on the flow backbones
FLOW_PANORAMA_METHODS = tuple(m for m in PANORAMA_METHODS if m != "syncdiffusion")


def flow_schedule(
    scheduler, num_inference_steps: int, sequence_length: int, sigmas=None, device=None, mu: float | None = None
) -> None:
    """The parents' schedule for a ``sequence_length``-token image: ``sigmas`` (None: the scheduler's own; dropped on
    a flow-sigma UniPC, which makes its own) and, where the scheduler shifts dynamically, the ``mu`` of that length
    (given, or ``calculate_shift`` with the scheduler's base / max lengths and shifts, as FluxPipeline and
    StableDiffusion3Pipeline compute it)."""
    config = scheduler.config
    if getattr(config, "use_flow_sigmas", False):
        sigmas = None
    kwargs = {}
    if config.get("use_dynamic_shifting", False):
        kwargs["mu"] = (
            mu
            if mu is not None
            else calculate_shift(
                sequence_length,
                config.get("base_image_seq_len", 256),
                config.get("max_image_seq_len", 4096),
                config.get("base_shift", 0.5),
                config.get("max_shift", 1.15),
            )
        )
    retrieve_timesteps(scheduler, num_inference_steps, device, sigmas=sigmas, **kwargs)


class FlowPanoramaMixin(CDGSPanoramaMixin):
    """The panorama body on a flow-matching transformer backbone (subclasses set ``_latent_multiple``, the latent px
    per token side, and may override :meth:`_schedule_sigmas`)."""

    _cdgs_methods = FLOW_PANORAMA_METHODS
    _cdgs_scheduler = "flow-euler"
    _tuple_has_nsfw = False  # FluxPipeline and StableDiffusion3Pipeline return (images,)

    def _window_model(self):
        return self.transformer

    def _default_window(self) -> int:
        return self.default_sample_size  # 128 latent px: the 1024-px image both families are trained at

    def _window_tokens(self, args) -> int:
        """Tokens in one window: the sequence length every model call sees."""
        window = args.window_size if isinstance(args.window_size, int) else self._default_window()
        height = args.height // self.vae_scale_factor if isinstance(args.height, int) else window
        p = self._latent_multiple
        return (min(window, height) // p) * (window // p)

    _linspace_sigmas = False  # the parent hands set_timesteps linspace(1, 1 / T, T) (FluxPipeline, ZImagePipeline)
    # the parent packs 2 x 2 latent px into each token of its latents (FluxPipeline, QwenImagePipeline): the body
    # composes the unpacked latent, draws the parent's noise unpacked, and rounds sizes off the grid as the parent
    _packed_tokens = False

    def _latent_channels(self) -> int:
        # a packed token holds 2 x 2 latent pixels
        return self.transformer.config.in_channels // (4 if self._packed_tokens else 1)

    def _round_size_as_the_parent(self, args) -> None:
        """The packing parents round a height or width that is not a multiple of 16 px down to one, with a
        warning (their ``check_inputs``' words)."""
        if not self._packed_tokens:
            return
        grid = self.vae_scale_factor * 2
        h, w = args.height, args.width
        sizes = [v for v in (h, w) if isinstance(v, int) and not isinstance(v, bool)]
        if any(v > grid and v % grid for v in sizes):
            logger.warning(
                f"`height` and `width` have to be divisible by {grid} but are {h} and {w}. Dimensions will be resized "
                "accordingly"
            )
            for name in ("height", "width"):
                value = getattr(args, name)
                if isinstance(value, int) and not isinstance(value, bool) and value > grid:
                    setattr(args, name, value // grid * grid)

    def _initial_latents(self, args, population: int, dtype, device, generator) -> torch.Tensor:
        if not self._packed_tokens:
            return super()._initial_latents(args, population, dtype, device, generator)
        if args.latents is not None:
            return args.latents.to(device=device, dtype=dtype)
        f = self.vae_scale_factor
        shape = (population, self._latent_channels(), args.height // f, args.width // f)
        # the parent draws the same noise in the same order and packs it; the flow starts at s = 1 (pure noise)
        return randn_tensor(shape, generator=generator, device=device, dtype=dtype)

    def _schedule_sigmas(self, num_inference_steps: int):
        """The sigmas the parent hands ``set_timesteps`` (None: the scheduler's own)."""
        if self._linspace_sigmas:
            return np.linspace(1.0, 1 / num_inference_steps, num_inference_steps)
        return None

    def _schedule_mu(self, tokens: int, num_inference_steps: int) -> float | None:
        """The dynamic shift for one window's ``tokens`` (None: the scheduler's ``calculate_shift``)."""
        return None

    def _set_schedule(self, scheduler, num_inference_steps: int, args, device=None) -> None:
        sigmas = self._schedule_sigmas(num_inference_steps)
        tokens = self._window_tokens(args)
        mu = self._schedule_mu(tokens, num_inference_steps)
        flow_schedule(scheduler, num_inference_steps, tokens, sigmas, device, mu=mu)

    def _flow_decode(self, z):
        """The flow VAEs' decode: ``z / scaling_factor + shift_factor``; a one-frame video VAE's (Qwen-Image's, with
        ``latents_mean`` / ``latents_std``): ``z * std + mean`` per channel, as frame 0 of a clip."""
        config = self.vae.config
        if getattr(config, "latents_mean", None) is not None:
            mean = torch.tensor(config.latents_mean).view(1, -1, 1, 1, 1).to(z.device, self.vae.dtype)
            inverse_std = 1.0 / torch.tensor(config.latents_std).view(1, -1, 1, 1, 1).to(z.device, self.vae.dtype)
            clip = z.to(self.vae.dtype).unsqueeze(2) / inverse_std + mean  # the parent's arithmetic
            return self.vae.decode(clip, return_dict=False)[0][:, :, 0]
        z = z.to(self.vae.dtype) / config.scaling_factor + (config.shift_factor or 0.0)
        return self.vae.decode(z, return_dict=False)[0]
