"""Closed-form demo components that keep the diffusers interfaces the CDGS pipelines call, and save / load with
``from_pretrained``.

* :class:`DemoPanoramaUNet` / :class:`DemoVideoTransformer` — the exact noise (or v) prediction of a mixture of
  full-covariance Gaussians over windows, one Gaussian per style, fitted in closed form to encoded training crops
  (``python -m cdgs_gen.synthetic.fit_demo_models``); with ``prediction_type="flow_prediction"`` the same mixture
  answers as a flow-matching model (the velocity at flow level ``timestep / num_train_timesteps``). The prompt
  selects the style through the text encoder's output; a prompt that names no style leaves every style possible
  (the multimodal case).
* :class:`DemoTextEncoder` — marks, per token position, which style word starts there (no learned weights).
* :class:`DemoAutoencoder` / :class:`DemoVideoAutoencoder` — latent = the image at 1/8 resolution (RGB in [-1, 1]);
  decoding upsamples (bilinear), and for video is causal as CogVideoX's VAE: latent frame 0 is one pixel frame,
  every later latent four frames interpolated from the previous latent.

These are demo models for the synthetic worlds, not image models: they show what composition, resampling and
pruning do, with numbers anyone can reproduce offline in seconds.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.autoencoders.vae import DecoderOutput
from diffusers.models.modeling_utils import ModelMixin
from diffusers.utils import BaseOutput


class _Output(BaseOutput):
    sample: torch.Tensor


class _PointLatent:
    """The ``latent_dist`` of a deterministic encoder: mode, mean and samples are the latent itself (so diffusers'
    ``retrieve_latents`` works on it as on an AutoencoderKL's posterior)."""

    def __init__(self, latent: torch.Tensor):
        self.mean = latent

    def mode(self) -> torch.Tensor:
        return self.mean

    def sample(self, generator=None) -> torch.Tensor:
        return self.mean


class _EncoderOutput(BaseOutput):
    latent_dist: _PointLatent


def _upsampling_inverse(images: torch.Tensor, factor: int) -> torch.Tensor:
    """`(N, C, H, W)` -> `(N, C, H / f, W / f)`: the least-squares inverse of the bilinear x f upsampling that
    :meth:`DemoAutoencoder.decode` does, one axis at a time (it is separable and linear), so ``encode(decode(z))`` is
    ``z`` to float precision wherever the decode did not clamp."""
    out = images.double()
    for dim in (2, 3):
        n = out.shape[dim] // factor
        eye = torch.eye(n, dtype=torch.float64)[None, None]  # (1, 1, n, n): column j is the j-th unit latent
        up = F.interpolate(eye, size=(n * factor, n), mode="bilinear", align_corners=False)[0, 0]  # (n f, n)
        inverse = torch.linalg.pinv(up)  # (n, n f)
        out = torch.movedim(torch.movedim(out, dim, -1) @ inverse.T, -1, dim)
    return out.to(images.dtype)


def mixture_posterior(x: torch.Tensor, abar: torch.Tensor, means, eigvecs, eigvals, log_prior: torch.Tensor):
    """Exact (eps, x0) of a mixture of Gaussians N(mu_k, U_k diag(l_k) U_k^T) at VP level ``abar``.

    Noisy component k is N(sqrt(abar) mu_k, U_k diag(abar l_k + 1 - abar) U_k^T); with y = U_k^T (x - sqrt(abar) mu_k),
    d = abar l_k + 1 - abar: score_k = -U_k (y / d), log p_k = -(sum y^2 / d + sum log d) / 2 + log prior_k,
    eps = -sqrt(1 - abar) sum_k r_k score_k and the posterior mean E[x0 | x] = sum_k r_k (mu_k + sqrt(abar) U_k (l_k
    y / d)) — no division by sqrt(abar), so zero-terminal-SNR levels (abar = 0) are exact too.
    ``x`` `(N, D)`, ``abar`` `(N, 1)`, ``log_prior`` `(N, K)`.
    """
    sa, s1 = abar.sqrt(), (1 - abar).sqrt()
    d = abar[:, None, :] * eigvals[None] + (1 - abar)[:, None, :]  # (N, K, D)
    centred = x[:, None, :] - sa[:, None, :] * means[None]  # (N, K, D)
    y = torch.einsum("nkd,kde->nke", centred, eigvecs)  # (N, K, D): U^T (x - sqrt(a) mu)
    logp = -0.5 * ((y**2 / d).sum(-1) + d.log().sum(-1)) + log_prior
    resp = torch.softmax(logp, dim=1)  # (N, K)
    direction = torch.einsum("nke,kde->nkd", y / d, eigvecs)  # U (y / d)
    shrink = torch.einsum("nke,kde->nkd", eigvals[None] * y / d, eigvecs)  # U (l y / d)
    eps = s1 * (resp[..., None] * direction).sum(1)
    x0 = (resp[..., None] * (means[None] + sa[:, None, :] * shrink)).sum(1)
    return eps, x0


class _WindowGaussianMixture(ModelMixin, ConfigMixin):
    """Buffers and math shared by the demo UNet and the demo transformer."""

    def _init_buffers(self, num_styles: int, dim: int, num_train_timesteps: int):
        self.register_buffer("means", torch.zeros(num_styles, dim))
        self.register_buffer("eigvecs", torch.eye(dim).expand(num_styles, dim, dim).clone())
        self.register_buffer("eigvals", torch.ones(num_styles, dim))
        self.register_buffer("alphas_cumprod", torch.linspace(0.9999, 0.0001, num_train_timesteps))

    def set_mixture(self, means, covariances, alphas_cumprod):
        """Stores per-style window means `(K, D)` and covariances `(K, D, D)` (eigendecomposed here)."""
        eigvals, eigvecs = torch.linalg.eigh(covariances.double())
        self.means.copy_(means)
        self.eigvecs.copy_(eigvecs)
        self.eigvals.copy_(eigvals.clamp(min=1e-6))
        self.alphas_cumprod.copy_(torch.as_tensor(alphas_cumprod))

    def style_log_prior(self, encoder_hidden_states, batch: int, device) -> torch.Tensor:
        k = self.config.num_styles
        if encoder_hidden_states is None:
            return torch.zeros(batch, k, device=device)
        named = encoder_hidden_states[..., :k].float().amax(dim=1) > 0.5  # (N, K): style words in the prompt
        any_named = named.any(dim=1, keepdim=True)
        return torch.where(any_named & ~named, torch.full_like(named, -1e4, dtype=torch.float32), 0.0)

    # Rows per matrix product. BLAS picks its kernel (and so its rounding) by the number of rows, so a model that
    # multiplied whatever batch it was given would answer a row differently with other rows beside it. Fixed-size
    # blocks (the last one zero-padded) make every row's answer independent of its batch: results then do not depend
    # on ``max_batch_windows`` or on how a parallel search splits the rows between processes.
    BLOCK_ROWS = 16

    def _blocked_posterior(self, flat: torch.Tensor, abar: torch.Tensor, log_prior: torch.Tensor):
        n, r = flat.shape[0], self.BLOCK_ROWS
        pad = (-n) % r
        if pad:
            flat = torch.cat([flat, flat.new_zeros(pad, flat.shape[1])])
            abar = torch.cat([abar, abar[-1:].expand(pad, -1)])
            log_prior = torch.cat([log_prior, log_prior.new_zeros(pad, log_prior.shape[1])])
        args = (self.means.double(), self.eigvecs.double(), self.eigvals.double())
        parts = [
            mixture_posterior(flat[s : s + r], abar[s : s + r], *args, log_prior[s : s + r])
            for s in range(0, n + pad, r)
        ]
        return torch.cat([p[0] for p in parts])[:n], torch.cat([p[1] for p in parts])[:n]

    def predict(self, x: torch.Tensor, timestep, encoder_hidden_states) -> torch.Tensor:
        n = x.shape[0]
        flat = x.reshape(n, -1).double()
        if flat.shape[1] != self.means.shape[1]:
            raise ValueError(
                f"the demo model works on windows of {self.means.shape[1]} values ({self.window_description()}); "
                f"got windows of shape {tuple(x.shape[1:])}."
            )
        t = torch.as_tensor(timestep, device=x.device).float().reshape(-1)
        t = t.expand(n) if t.numel() == 1 else t
        log_prior = self.style_log_prior(encoder_hidden_states, n, x.device).double()
        if self.config.prediction_type == "flow_prediction":
            # a flow-matching model of the same mixture: timestep s * T on the flow sample (1 - s) x0 + s eps, whose
            # VP form x_s / k sits at abar = (1 - s)^2 / k^2; the answer is the velocity eps - x0
            sigma = (t.double() / self.config.num_train_timesteps).clamp(0, 1)[:, None]
            k = ((1 - sigma) ** 2 + sigma**2).sqrt()
            eps, x0 = self._blocked_posterior(flat / k, (1 - sigma) ** 2 / k**2, log_prior)
            return (eps - x0).reshape(x.shape).to(x.dtype)
        ac = self.alphas_cumprod.double()
        lo = t.floor().long().clamp(0, len(ac) - 1)
        hi = (lo + 1).clamp(max=len(ac) - 1)
        frac = (t - lo).double()
        # between table entries sigma is interpolated linearly (as diffusers' Euler does); on an entry, the table
        sig_lo = ((1 - ac[lo]) / ac[lo].clamp(min=1e-20)).sqrt()
        sig_hi = ((1 - ac[hi]) / ac[hi].clamp(min=1e-20)).sqrt()
        between = 1 / (1 + (sig_lo * (1 - frac) + sig_hi * frac) ** 2)
        abar = torch.where(frac > 0, between, ac[lo])[:, None]
        eps, x0 = self._blocked_posterior(flat, abar, log_prior)
        if self.config.prediction_type == "v_prediction":
            out = abar.sqrt() * eps - (1 - abar).sqrt() * x0
        else:
            out = eps
        return out.reshape(x.shape).to(x.dtype)


class DemoPanoramaUNet(_WindowGaussianMixture):
    """A UNet2DConditionModel stand-in: ``forward(sample, timestep, encoder_hidden_states) -> sample``."""

    @register_to_config
    def __init__(
        self,
        num_styles: int = 4,
        in_channels: int = 3,
        out_channels: int = 3,
        sample_size: int = 16,
        window_height: int = 8,
        num_train_timesteps: int = 1000,
        prediction_type: str = "epsilon",
        time_cond_proj_dim: int | None = None,
        style_names: tuple = (),
    ):
        super().__init__()
        self._init_buffers(num_styles, in_channels * window_height * sample_size, num_train_timesteps)

    def window_description(self) -> str:
        return f"{self.config.in_channels} x {self.config.window_height} x {self.config.sample_size} latent windows"

    def forward(self, sample, timestep, encoder_hidden_states=None, return_dict: bool = True, **kwargs):
        out = self.predict(sample, timestep, encoder_hidden_states)
        return _Output(sample=out) if return_dict else (out,)


class DemoVideoTransformer(_WindowGaussianMixture):
    """A CogVideoXTransformer3DModel stand-in on `(N, F, C, H, W)` latent windows; predicts v."""

    @register_to_config
    def __init__(
        self,
        num_styles: int = 4,
        in_channels: int = 3,
        out_channels: int = 3,
        sample_frames: int = 13,
        sample_height: int = 8,
        sample_width: int = 8,
        patch_size: int = 2,
        patch_size_t: int | None = None,
        temporal_compression_ratio: int = 4,
        use_rotary_positional_embeddings: bool = False,
        attention_head_dim: int = 8,
        num_train_timesteps: int = 1000,
        prediction_type: str = "v_prediction",
        style_names: tuple = (),
    ):
        super().__init__()
        frames = (sample_frames - 1) // temporal_compression_ratio + 1
        self._init_buffers(num_styles, frames * in_channels * sample_height * sample_width, num_train_timesteps)

    def window_description(self) -> str:
        c = self.config
        frames = (c.sample_frames - 1) // c.temporal_compression_ratio + 1
        return f"{frames} x {c.in_channels} x {c.sample_height} x {c.sample_width} latent windows"

    def forward(
        self,
        hidden_states,
        encoder_hidden_states=None,
        timestep=None,
        image_rotary_emb=None,
        attention_kwargs=None,
        return_dict: bool = True,
        **kwargs,
    ):
        out = self.predict(hidden_states, timestep, encoder_hidden_states)
        return _Output(sample=out) if return_dict else (out,)


class DemoTextEncoder(ModelMixin, ConfigMixin):
    """Marks where a style word starts in the token ids: `(B, L)` -> hidden states `(B, L, hidden_size)`."""

    @register_to_config
    def __init__(self, style_token_ids: tuple = (), hidden_size: int = 4, use_attention_mask: bool = False):
        super().__init__()
        self.register_buffer("_anchor", torch.zeros(1))  # gives the module a dtype and a device

    def forward(self, input_ids, attention_mask=None, output_hidden_states=None, return_dict=None, **kwargs):
        batch, length = input_ids.shape
        hidden = torch.zeros(batch, length, self.config.hidden_size, device=input_ids.device, dtype=self._anchor.dtype)
        for k, ids in enumerate(self.config.style_token_ids):
            ids = torch.tensor(ids, device=input_ids.device)
            if len(ids) == 0 or len(ids) > length:
                continue
            windows = input_ids.unfold(1, len(ids), 1)  # (B, L - n + 1, n)
            hit = (windows == ids).all(-1)
            hidden[:, : hit.shape[1], k] = hit.to(hidden.dtype)
        return (hidden,)


class DemoAutoencoder(ModelMixin, ConfigMixin):
    """An AutoencoderKL stand-in: latent = 1/8-resolution image (RGB in [-1, 1]); decode upsamples."""

    @register_to_config
    def __init__(
        self,
        in_channels: int = 3,
        out_channels: int = 3,
        latent_channels: int = 3,
        block_out_channels: tuple = (3, 3, 3, 3),
        scaling_factor: float = 1.0,
        force_upcast: bool = False,
        sample_size: int = 128,
    ):
        super().__init__()
        self.register_buffer("_anchor", torch.zeros(1))
        self.use_tiling = False
        self.use_slicing = False

    @property
    def factor(self) -> int:
        return 2 ** (len(self.config.block_out_channels) - 1)

    def enable_tiling(self, use_tiling: bool = True):
        self.use_tiling = use_tiling

    def disable_tiling(self):
        self.use_tiling = False

    def enable_slicing(self):
        self.use_slicing = True

    def disable_slicing(self):
        self.use_slicing = False

    def decode(self, z, return_dict: bool = True, generator=None):
        image = F.interpolate(z.float(), scale_factor=self.factor, mode="bilinear", align_corners=False).clamp(-1, 1)
        return DecoderOutput(sample=image.to(z.dtype)) if return_dict else (image.to(z.dtype),)

    def encode(self, x, return_dict: bool = True):
        """`(N, 3, H, W)` images in [-1, 1] -> their latents (see :func:`_upsampling_inverse`), as AutoencoderKL's
        ``encode`` returns them (``.latent_dist.mode()``)."""
        latent = _upsampling_inverse(x.float(), self.factor).to(x.dtype)
        return _EncoderOutput(latent_dist=_PointLatent(latent)) if return_dict else (_PointLatent(latent),)


class DemoVideoAutoencoder(DemoAutoencoder):
    """An AutoencoderKLCogVideoX stand-in: `(B, C, F, H, W)` latents; causal in time (frame 0 -> 1, others -> 4)."""

    @register_to_config
    def __init__(
        self,
        in_channels: int = 3,
        out_channels: int = 3,
        latent_channels: int = 3,
        block_out_channels: tuple = (3, 3, 3, 3),
        scaling_factor: float = 1.0,
        force_upcast: bool = False,
        sample_size: int = 64,
        temporal_compression_ratio: int = 4,
    ):
        super().__init__()

    def encode(self, x, return_dict: bool = True):
        """`(B, 3, F, H, W)` frames -> `(B, 3, 1 + (F - 1) / 4, H / 8, W / 8)` latents, causal as CogVideoX's VAE:
        latent 0 is frame 0, latent k the frame 4k (which :meth:`decode` reproduces exactly; the three frames before
        it are the interpolation from latent k - 1)."""
        r = self.config.temporal_compression_ratio
        b, c, f, h, w = x.shape
        if (f - 1) % r:
            raise ValueError(f"the demo video VAE encodes {r}k+1 frames, got {f}.")
        picked = x[:, :, ::r]  # frames 0, r, 2r, ...
        flat = picked.permute(0, 2, 1, 3, 4).reshape(-1, c, h, w)
        latent = _upsampling_inverse(flat.float(), self.factor).reshape(b, -1, c, h // self.factor, w // self.factor)
        latent = latent.permute(0, 2, 1, 3, 4).to(x.dtype)
        return _EncoderOutput(latent_dist=_PointLatent(latent)) if return_dict else (_PointLatent(latent),)

    def decode(self, z, return_dict: bool = True, generator=None):
        b, c, f, h, w = z.shape
        r = self.config.temporal_compression_ratio
        frames = [z[:, :, 0]]
        for k in range(1, f):
            for j in range(1, r + 1):  # four frames per later latent, moving from the previous latent to this one
                frames.append(z[:, :, k - 1] + (z[:, :, k] - z[:, :, k - 1]) * (j / r))
        stacked = torch.stack(frames, dim=2).float()  # (B, C, 1 + r (F - 1), H, W)
        flat = stacked.permute(0, 2, 1, 3, 4).reshape(-1, c, h, w)
        up = F.interpolate(flat, scale_factor=self.factor, mode="bilinear", align_corners=False).clamp(-1, 1)
        video = up.reshape(b, -1, c, h * self.factor, w * self.factor).permute(0, 2, 1, 3, 4).to(z.dtype)
        return DecoderOutput(sample=video) if return_dict else (video,)
