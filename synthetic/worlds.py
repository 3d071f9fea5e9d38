"""Synthetic worlds with known ground truth: wide scenes and moving-subject clips in K discrete styles.

Both worlds are linear-Gaussian along the composed axis: a sample of style ``s`` is ``mean_s + loadings_s z +
noise`` with a stationary Gaussian process ``z`` along the width (panorama) or time (video). Hence

* any crop of a long sample is an exact sample of the window distribution, and neighbouring crops of the same
  sample agree on their overlap — the window model can compose (REFERENCES.md: a copy-only model cannot);
* the window distribution is a mixture of K Gaussians (one per style), the multimodal case in which naive
  composition mixes styles;
* the in-distribution check needs no learned model: the exact negative log-likelihood of a window under each style.

Values live in latent space, which for the demo models is the image at 1/8 resolution with channels = RGB in
[-1, 1] (the demo VAE upsamples); so a sample can be looked at directly.

**Smoothness.** ``noise_std`` is the per-value noise floor of the window covariance. Today's worlds (0.04) hide a
seam: a jump of a few hundredths between two columns or frames costs little next to independent noise of that size.
:meth:`GaussianWorld.smooth` divides the floor's variance by 100 (std 0.004), as real skies, walls and water are
smooth: there a jump is far less likely than any lone sample (:func:`seam_cost` says by how much, in nats).
:func:`check_every_offset` judges every crop at stride 1, not at the plan's windows, and :func:`seam_ratio` measures
the difference energy across window boundaries of a decoded output against the same statistic elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

# The smooth variants' noise floor: the variance of today's floor (noise_std 0.04) over 100.
SMOOTH_FLOOR_RATIO = 0.01


def _se_kernel(n: int, lengthscale: float, variance: float) -> torch.Tensor:
    pos = torch.arange(n, dtype=torch.float64)
    return variance * torch.exp(-0.5 * ((pos[:, None] - pos[None, :]) / lengthscale) ** 2)


def _sample_gp(n: int, lengthscale: float, variance: float, count: int, generator) -> torch.Tensor:
    """`(count, n)` draws of a zero-mean squared-exponential GP on 0..n-1."""
    k = _se_kernel(n, lengthscale, variance) + 1e-6 * torch.eye(n, dtype=torch.float64)
    chol = torch.linalg.cholesky(k)
    return torch.randn(count, n, generator=generator, dtype=torch.float64) @ chol.T


PANORAMA_STYLES = {  # sky top, sky at the horizon, ground, ridgeline colour (RGB in [-1, 1])
    "day": ((-0.6, 0.0, 0.9), (0.3, 0.6, 0.95), (-0.4, 0.35, -0.5), (-0.2, -0.1, 0.3)),
    "sunset": ((0.3, -0.5, 0.2), (0.95, 0.35, -0.4), (-0.5, -0.6, -0.5), (0.4, -0.4, 0.1)),
    "night": ((-0.95, -0.95, -0.6), (-0.6, -0.6, -0.1), (-0.9, -0.85, -0.8), (0.3, 0.3, 0.5)),
    "desert": ((0.1, 0.5, 0.9), (0.8, 0.75, 0.6), (0.7, 0.35, -0.1), (-0.2, -0.4, -0.6)),
}

VIDEO_SUBJECTS = {  # subject colour (RGB in [-1, 1])
    "red": (0.9, -0.7, -0.7),
    "green": (-0.7, 0.85, -0.6),
    "blue": (-0.6, -0.5, 0.95),
    "yellow": (0.9, 0.85, -0.8),
}


@dataclass
class GaussianWorld:
    """Shared machinery: per-style window mean and covariance, exact window NLL, style identity."""

    def style_names(self) -> list[str]:
        raise NotImplementedError

    def window_moments(self, style: str, window: int) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def smooth(self, floor_ratio: float = SMOOTH_FLOOR_RATIO):
        """The same world with its per-value noise floor's variance times ``floor_ratio`` (default 1/100)."""
        if not 0 < floor_ratio <= 1:
            raise ValueError(f"`floor_ratio` must be in (0, 1], got {floor_ratio!r}.")
        return replace(self, noise_std=self.noise_std * floor_ratio**0.5)

    @property
    def is_smooth(self) -> bool:
        return self.noise_std < 0.04 - 1e-12

    def _distributions(self, window: int) -> list:
        # the Cholesky factors of every style's window covariance, once per window size (checking every offset of
        # a long sample asks for the same few thousand-dimensional Gaussians hundreds of times)
        cache = self.__dict__.setdefault("_nll_cache", {})
        key = (window, self.noise_std)
        if key not in cache:
            cache[key] = [
                torch.distributions.MultivariateNormal(*self.window_moments(style, window))
                for style in self.style_names()
            ]
        return cache[key]

    def window_nll(self, windows: torch.Tensor, window: int) -> torch.Tensor:
        """`(N, *window_shape)` -> `(N, K)` exact negative log-likelihood per style, per dimension (nats)."""
        x = windows.reshape(windows.shape[0], -1).double()
        out = [-dist.log_prob(x) / x.shape[1] for dist in self._distributions(window)]
        return torch.stack(out, dim=1)


@dataclass
class PanoramaWorld(GaussianWorld):
    """Wide scenes: sky gradient above a horizon, ground below, a ridgeline whose brightness wanders along the width.

    Attributes:
        height: latent rows (8 = 64 px).
        horizon: the horizon row.
        ridge_lengthscale: GP lengthscale of the ridgeline along the width, in latent columns.
        ridge_std: ridgeline amplitude.
        noise_std: independent pixel noise.
    """

    height: int = 8
    horizon: float = 4.0
    ridge_lengthscale: float = 4.0
    ridge_std: float = 0.6
    noise_std: float = 0.04
    styles: dict = field(default_factory=lambda: dict(PANORAMA_STYLES))

    def style_names(self) -> list[str]:
        return list(self.styles)

    def profile(self, style: str) -> tuple[torch.Tensor, torch.Tensor]:
        """`(3, H)` mean column and `(3, H)` ridgeline loading of a style."""
        top, horizon, ground, ridge = (torch.tensor(c, dtype=torch.float64) for c in self.styles[style])
        rows = torch.arange(self.height, dtype=torch.float64)
        t = (rows / max(self.horizon - 1, 1)).clamp(0, 1)
        sky = top[:, None] * (1 - t) + horizon[:, None] * t
        mean = torch.where(rows[None] < self.horizon, sky, ground[:, None].expand(3, self.height))
        bump = torch.exp(-0.5 * ((rows - (self.horizon - 0.5)) / 0.9) ** 2)
        loading = ridge[:, None] * bump[None]
        return mean, loading

    def sample(self, style: str, width: int, count: int = 1, generator=None) -> torch.Tensor:
        """`(count, 3, H, width)` scenes of one style (each a different ridgeline)."""
        mean, loading = self.profile(style)
        g = _sample_gp(width, self.ridge_lengthscale, self.ridge_std**2, count, generator)  # (count, W)
        scene = mean[None, :, :, None] + loading[None, :, :, None] * g[:, None, None, :]
        noise = torch.randn(scene.shape, generator=generator, dtype=torch.float64) * self.noise_std
        return scene + noise

    def window_moments(self, style: str, window: int):
        """Mean `(D,)` and covariance `(D, D)` of a `(3, H, window)` crop of one style (flattened row-major)."""
        mean, loading = self.profile(style)
        m = mean[:, :, None].expand(3, self.height, window).reshape(-1)
        kg = _se_kernel(window, self.ridge_lengthscale, self.ridge_std**2)
        a = loading.reshape(-1)  # (3 * H,)
        cov = torch.kron(torch.outer(a, a), kg) + self.noise_std**2 * torch.eye(
            a.numel() * window, dtype=torch.float64
        )
        return m, cov


@dataclass
class VideoWorld(GaussianWorld):
    """Clips of one coloured subject (a blob) drifting smoothly over a grey background.

    The blob's small translation follows a GP in time (a first-order shift of its mean image), so motion is
    continuous; a window is in distribution only if one subject keeps its colour and moves smoothly.
    """

    size: int = 8
    blob_radius: float = 2.0
    motion_lengthscale: float = 3.0
    motion_std: float = 0.8
    noise_std: float = 0.04
    background: tuple = (0.1, 0.1, 0.1)
    subjects: dict = field(default_factory=lambda: dict(VIDEO_SUBJECTS))

    def style_names(self) -> list[str]:
        return list(self.subjects)

    def frame_basis(self, style: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`(3, S, S)` mean frame and its horizontal / vertical derivatives (the motion directions)."""
        colour = torch.tensor(self.subjects[style], dtype=torch.float64)
        bg = torch.tensor(self.background, dtype=torch.float64)
        pos = torch.arange(self.size, dtype=torch.float64) - (self.size - 1) / 2
        r2 = pos[:, None] ** 2 + pos[None, :] ** 2
        blob = torch.exp(-0.5 * r2 / self.blob_radius**2)
        mean = bg[:, None, None] + (colour - bg)[:, None, None] * blob[None]
        d_col = (colour - bg)[:, None, None] * (blob * (-pos[None, :] / self.blob_radius**2))[None]
        d_row = (colour - bg)[:, None, None] * (blob * (-pos[:, None] / self.blob_radius**2))[None]
        return mean, d_col, d_row

    def sample(self, style: str, frames: int, count: int = 1, generator=None) -> torch.Tensor:
        """`(count, frames, 3, S, S)` clips of one subject."""
        mean, d_col, d_row = self.frame_basis(style)
        u = _sample_gp(frames, self.motion_lengthscale, self.motion_std**2, count, generator)
        v = _sample_gp(frames, self.motion_lengthscale, self.motion_std**2, count, generator)
        clip = mean[None, None] + u[..., None, None, None] * d_col + v[..., None, None, None] * d_row
        return clip + torch.randn(clip.shape, generator=generator, dtype=torch.float64) * self.noise_std

    def window_moments(self, style: str, window: int):
        """Mean `(D,)` and covariance `(D, D)` of a `(window, 3, S, S)` clip of one style (flattened row-major)."""
        mean, d_col, d_row = self.frame_basis(style)
        m = mean[None].expand(window, *mean.shape).reshape(-1)
        kt = _se_kernel(window, self.motion_lengthscale, self.motion_std**2)
        dc, dr = d_col.reshape(-1), d_row.reshape(-1)
        cov = torch.kron(kt, torch.outer(dc, dc)) + torch.kron(kt, torch.outer(dr, dr))
        cov = cov + self.noise_std**2 * torch.eye(cov.shape[0], dtype=torch.float64)
        return m, cov


@dataclass
class CoherenceReport:
    """What the checker says about one long sample."""

    styles: list[str]  # per window, the most likely style
    nll: list[float]  # per window, the NLL under that style (nats per value)
    out_of_distribution: list[bool]  # per window, NLL above the threshold under every style
    switches: int  # style changes between consecutive windows
    coherent: bool  # one style throughout and every window in distribution

    @property
    def mean_nll(self) -> float:
        return sum(self.nll) / len(self.nll)

    @property
    def worst_nll(self) -> float:
        return max(self.nll)


def nll_threshold(world: GaussianWorld, window: int, quantile: float = 0.9999, count: int = 8000, seed: int = 0):
    """The ``quantile`` of true windows' best-style NLL: above it, a window is out of distribution."""
    gen = torch.Generator().manual_seed(seed)
    values = []
    for style in world.style_names():
        mean, cov = world.window_moments(style, window)
        chol = torch.linalg.cholesky(cov)
        x = (
            mean
            + torch.randn(count // len(world.style_names()), mean.numel(), generator=gen, dtype=torch.float64) @ chol.T
        )
        values.append(world.window_nll(x, window).min(dim=1).values)
    return torch.quantile(torch.cat(values), quantile).item()


def check_coherence(
    world: GaussianWorld, sample: torch.Tensor, axis: int, window: int, stride: int, threshold: float
) -> CoherenceReport:
    """Cuts ``sample`` (no batch) into windows along ``axis`` and judges each with the world's exact likelihood.

    Panorama: `(3, H, W)` with axis 2; video: `(F, 3, S, S)` with axis 0.
    """
    length = sample.shape[axis]
    starts = list(range(0, length - window + 1, stride))
    if starts[-1] + window < length:
        starts.append(length - window)
    windows = torch.stack([sample.narrow(axis, s, window) for s in starts])
    nll = world.window_nll(windows, window)
    best = nll.min(dim=1)
    names = world.style_names()
    styles = [names[i] for i in best.indices.tolist()]
    ood = (best.values > threshold).tolist()
    switches = sum(a != b for a, b in zip(styles, styles[1:]))
    return CoherenceReport(styles, best.values.tolist(), ood, switches, switches == 0 and not any(ood))


def check_every_offset(world: GaussianWorld, sample: torch.Tensor, axis: int, window: int, threshold: float):
    """:func:`check_coherence` at stride 1: every crop of ``window`` along ``axis``, wherever it starts, so a crop
    that straddles a window boundary of the generating plan is judged like any other (a seam cannot hide between
    the plan's windows)."""
    return check_coherence(world, sample, axis, window, 1, threshold)


def seam_cost(world: GaussianWorld, axis: int, window: int, jump: float, count: int = 256, seed: int = 0) -> dict:
    """What a seam costs on ``world``: exact windows of one style with a step of ``jump`` added to every value from
    the middle of the window on (the same image on both sides, shifted), against the same windows without it.

    Returns the mean NLL increase in nats per value and for the whole window, and the fraction of seamed windows
    still under the world's own 0.9999 quantile (:func:`nll_threshold`)."""
    gen = torch.Generator().manual_seed(seed)
    style = world.style_names()[0]
    mean, cov = world.window_moments(style, window)
    x = mean + torch.randn(count, mean.numel(), generator=gen, dtype=torch.float64) @ torch.linalg.cholesky(cov).T
    shape = _window_shape(world, window)
    x = x.reshape(count, *shape)
    step = torch.zeros(shape, dtype=torch.float64)
    step.narrow(axis, window // 2, window - window // 2).fill_(jump)
    before = world.window_nll(x, window).min(dim=1).values
    after = world.window_nll(x + step, window).min(dim=1).values
    threshold = nll_threshold(world, window)
    per_value = float((after - before).mean())
    return {
        "jump": jump,
        "nats_per_value": per_value,
        "nats_per_window": per_value * mean.numel(),
        "in_distribution": float((after <= threshold).double().mean()),
    }


def _window_shape(world: GaussianWorld, window: int) -> tuple[int, ...]:
    if isinstance(world, PanoramaWorld):
        return (3, world.height, window)
    return (window, 3, world.size, world.size)


def boundary_energy(
    sample: torch.Tensor, axis: int, gaps: list[int], band: int = 1, offset: int | None = None
) -> tuple[float, float]:
    """Mean squared difference between neighbours along ``axis`` in the bands at the ``gaps``, and the same mean over
    every other difference.

    A gap ``g`` sits between latent positions ``g - 1`` and ``g``. On a latent (``band=1``) its band is the one
    difference between them. On a decoded sample a latent step spreads over ``band`` differences (the decoder's
    upsampling), starting at difference ``band * g - offset``: ``offset = band // 2`` for the demo VAE's bilinear
    upsampling of a panorama's width (pixel ``8g - 4`` to ``8g + 4``), ``offset = band`` for its causal decode in
    time (frames ``4(g - 1)`` to ``4g`` move from latent ``g - 1`` to ``g``).

    Returns ``(at the gaps, elsewhere)``."""
    offset = (band // 2 if band > 1 else 1) if offset is None else offset
    diff = sample.double().diff(dim=axis).pow(2)
    diff = diff.movedim(axis, 0).reshape(diff.shape[axis], -1).mean(dim=1)  # (L - 1,) mean over the other axes
    at = torch.zeros(diff.shape[0], dtype=torch.bool)
    for g in gaps:
        lo = max(band * g - offset, 0)
        at[lo : lo + band] = True
    if not at.any() or at.all():
        raise ValueError(f"`gaps` must mark some but not all differences, got {gaps!r} on length {diff.shape[0] + 1}.")
    return float(diff[at].mean()), float(diff[~at].mean())


def seam_ratio(sample: torch.Tensor, axis: int, gaps: list[int], band: int = 1, offset: int | None = None) -> float:
    """The seam measure: difference energy across the window boundaries over the difference energy elsewhere
    (:func:`boundary_energy`). A stationary sample gives about 1 (the world's lone samples say how close); a seam at
    every boundary gives more. ``sample`` is one output, latent or decoded (`(C, H, W)` with ``axis=2``,
    `(C, F, H, W)` with ``axis=1``); ``gaps`` are boundaries in latent units."""
    at, elsewhere = boundary_energy(sample, axis, gaps, band, offset)
    return at / max(elsewhere, 1e-30)


def window_gaps(length: int, stride: int) -> list[int]:
    """The window boundaries of a plan with ``stride`` along ``length`` latent positions, as gaps: every multiple of
    the stride strictly inside (where one window starts and, with two-fold overlap, the one before the last ends)."""
    return list(range(stride, length, stride))
