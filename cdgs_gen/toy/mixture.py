"""The exact noise prediction of a Gaussian mixture, at any noise level of a diffusers scheduler.

For clean windows ``y ~ sum_k w_k N(mu_k, diag(s_k^2))`` the VP-noised ``x = sqrt(abar) y + sqrt(1-abar) eps``
is again a mixture, ``sum_k w_k N(sqrt(abar) mu_k, diag(abar s_k^2 + 1 - abar))``, so the optimal noise prediction
is known in closed form::

    eps*(x) = -sqrt(1 - abar) grad log p(x)
            = sqrt(1 - abar) sum_k r_k(x) (x - sqrt(abar) mu_k) / (abar s_k^2 + 1 - abar)

with responsibilities ``r_k``. A smoothed empirical distribution (one narrow component per training window) is the
special case ``from_samples``. Each window position may have its own mixture (``window_factor``), which is how a
chain with distinct first, middle and last factors is expressed.

Asked as a flow-matching model (``prediction_type="flow_prediction"``), the timestep is ``s * num_train_timesteps``
for the flow sample ``x_s = (1 - s) y + s eps`` (its VP form ``x_s / k`` at ``abar = (1 - s)^2 / k^2``,
``k = sqrt((1 - s)^2 + s^2)``) and the answer is the velocity ``eps* - E[y | x]``.
"""

from __future__ import annotations

import math

import torch

from ..compositor import WindowRows
from ..resampling import flow_abar

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample", "flow_prediction")


def abar_at_timestep(alphas_cumprod: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """VP noise level at a (possibly fractional) timestep, sigma interpolated linearly as diffusers' Euler does."""
    ac = alphas_cumprod.to(torch.float64)
    sigmas = ((1 - ac) / ac).sqrt()
    t = torch.as_tensor(t, dtype=torch.float64).clamp(0, len(ac) - 1)
    lo = t.floor().long()
    hi = (lo + 1).clamp(max=len(ac) - 1)
    frac = t - lo
    sigma = sigmas[lo] * (1 - frac) + sigmas[hi] * frac
    return 1.0 / (1.0 + sigma**2)


class GaussianMixtureDenoiser:
    """Exact window denoiser of a (per-window-position) diagonal Gaussian mixture.

    Args:
        means: `(F, K, D)` component means for F factors (or `(K, D)` for one factor shared by all windows).
        stds: same shape as ``means`` (or broadcastable): component standard deviations, positive.
        weights: `(F, K)` (or `(K,)`) mixture weights, positive (normalised here).
        alphas_cumprod: `(num_train_timesteps,)` of the sampling scheduler (its own, e.g. after an SNR shift); None
            for a flow-matching model, whose timestep is its flow level times ``num_train_timesteps``.
        window_factor: `(M,)` long, the factor each window index uses; None means factor 0 for every window.
        prediction_type: ``"epsilon"``, ``"v_prediction"``, ``"sample"`` or ``"flow_prediction"`` output.
        num_train_timesteps: the flow model's timestep scale (flow_prediction only).

    Calling it with `(N, *W)` windows (prod(W) == D), a timestep and :class:`WindowRows` returns `(N, *W)`.
    """

    def __init__(
        self,
        means: torch.Tensor,
        stds: torch.Tensor | float,
        weights: torch.Tensor | None,
        alphas_cumprod: torch.Tensor | None,
        window_factor: torch.Tensor | None = None,
        prediction_type: str = "epsilon",
        num_train_timesteps: int = 1000,
    ):
        means = torch.as_tensor(means, dtype=torch.float64)
        if means.ndim == 2:
            means = means[None]
        if means.ndim != 3:
            raise ValueError(f"`means` must have shape (F, K, D) or (K, D), got {tuple(means.shape)}.")
        stds = torch.as_tensor(stds, dtype=torch.float64).expand_as(means).clone()
        if (stds <= 0).any():
            raise ValueError("`stds` must be positive.")
        if weights is None:
            weights = torch.ones(means.shape[:2], dtype=torch.float64)
        weights = torch.as_tensor(weights, dtype=torch.float64)
        if weights.ndim == 1:
            weights = weights[None]
        weights = weights.expand(means.shape[:2])
        if (weights <= 0).any():
            raise ValueError("`weights` must be positive.")
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"`prediction_type` must be one of {PREDICTION_TYPES}, got {prediction_type!r}.")
        if (alphas_cumprod is None) != (prediction_type == "flow_prediction"):
            raise ValueError(
                "`alphas_cumprod` must be given for a diffusion model and None for a flow-matching model "
                f"(prediction_type='flow_prediction'); got prediction_type={prediction_type!r} and alphas_cumprod "
                f"{'None' if alphas_cumprod is None else 'given'}."
            )
        self.means, self.stds = means, stds
        self.log_weights = (weights / weights.sum(dim=1, keepdim=True)).log()
        self.alphas_cumprod = None if alphas_cumprod is None else torch.as_tensor(alphas_cumprod, dtype=torch.float64)
        self.num_train_timesteps = num_train_timesteps
        self.window_factor = None if window_factor is None else torch.as_tensor(window_factor, dtype=torch.long)
        self.prediction_type = prediction_type
        self.calls = 0

    @classmethod
    def from_samples(cls, samples: torch.Tensor, bandwidth: float, alphas_cumprod: torch.Tensor, **kwargs):
        """Smoothed empirical distribution: one component of std ``bandwidth`` per row of `(n, D)` ``samples``."""
        samples = torch.as_tensor(samples, dtype=torch.float64).reshape(samples.shape[0], -1)
        return cls(samples, bandwidth, None, alphas_cumprod, **kwargs)

    def _factor(self, rows: WindowRows | None, n: int, device) -> torch.Tensor:
        if self.means.shape[0] == 1:
            return torch.zeros(n, dtype=torch.long, device=device)
        if rows is None or self.window_factor is None:
            raise ValueError("a multi-factor mixture needs `rows` and a `window_factor` map.")
        return self.window_factor.to(device)[rows.window_index]

    def posterior(self, x: torch.Tensor, abar: torch.Tensor, factor: torch.Tensor):
        """Responsibilities `(N, K)`, noisy means `(N, K, D)` and variances `(N, K, D)` at level ``abar``."""
        mu = self.means.to(x.device)[factor] * abar.sqrt()
        var = self.stds.to(x.device)[factor] ** 2 * abar + (1 - abar)
        diff = x[:, None, :] - mu
        logp = -0.5 * ((diff**2) / var + var.log() + math.log(2 * math.pi)).sum(-1)
        logp = logp + self.log_weights.to(x.device)[factor]
        return torch.softmax(logp, dim=1), mu, var

    def eps(self, x: torch.Tensor, abar: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
        resp, mu, var = self.posterior(x, abar, factor)
        score = -(resp[..., None] * (x[:, None, :] - mu) / var).sum(1)
        return -(1 - abar).sqrt() * score

    def posterior_mean(self, x: torch.Tensor, abar: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
        """E[y | x] at VP level ``abar``: ``sum_k r_k (mu_k + sqrt(abar) s_k^2 (x - sqrt(abar) mu_k) / var_k)`` (no
        division by sqrt(abar), so exact at zero SNR too)."""
        resp, mu, var = self.posterior(x, abar, factor)
        stds2 = self.stds.to(x.device)[factor] ** 2
        means = self.means.to(x.device)[factor]
        return (resp[..., None] * (means + abar.sqrt() * stds2 * (x[:, None, :] - mu) / var)).sum(1)

    def _velocity(self, x: torch.Tensor, t, factor: torch.Tensor) -> torch.Tensor:
        sigma = (torch.as_tensor(t, dtype=torch.float64).cpu() / self.num_train_timesteps).clamp(0, 1).to(x.device)
        abar = flow_abar(sigma)
        vp = x / ((1 - sigma) ** 2 + sigma**2).sqrt()
        return self.eps(vp, abar, factor) - self.posterior_mean(vp, abar, factor)

    def __call__(self, windows: torch.Tensor, t, rows: WindowRows | None = None) -> torch.Tensor:
        self.calls += 1
        shape, dtype = windows.shape, windows.dtype
        x = windows.reshape(shape[0], -1).to(torch.float64)
        if x.shape[1] != self.means.shape[2]:
            raise ValueError(
                f"windows have {x.shape[1]} values each, the mixture has dimension {self.means.shape[2]}."
            )
        factor = self._factor(rows, x.shape[0], x.device)
        if self.prediction_type == "flow_prediction":
            return self._velocity(x, t, factor).reshape(shape).to(dtype)
        abar = abar_at_timestep(self.alphas_cumprod, torch.as_tensor(t, dtype=torch.float64).cpu()).to(x.device)
        eps = self.eps(x, abar, factor)
        if self.prediction_type == "epsilon":
            out = eps
        elif self.prediction_type == "sample":
            out = (x - (1 - abar).sqrt() * eps) / abar.sqrt()
        else:
            x0 = (x - (1 - abar).sqrt() * eps) / abar.sqrt()
            out = abar.sqrt() * eps - (1 - abar).sqrt() * x0
        return out.reshape(shape).to(dtype)
