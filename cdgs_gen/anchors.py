"""Anchors: positions held at fixed clean values (a user's photo, a clip's frames, keyframes, a chain's ends), and
the optional blend that lets the anchored positions next to generated content be re-rendered late in a run."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .resampling import Generator, ResamplingScheduler


@dataclass
class Anchors:
    """Fixed clean values at some positions (e.g. the start and goal of a chain), inpainted at every level.

    Attributes:
        mask: bool tensor broadcastable to the latent, True where the value is fixed.
        values: clean values broadcastable to the latent (only read where ``mask`` is True).
        release: None (every anchored position held at every level and returned exactly), or a float tensor shaped
            like ``mask``: the share of a parallel composition's levels, counted from its first, that each anchored
            position is held for before it is generated like any other (1: held throughout, returned exactly).
            :meth:`blended` makes one. The sequential composition holds every anchored position as it builds the
            sequence; the release acts in its harmonisation pass and in the parallel compositions.
    """

    mask: torch.Tensor
    values: torch.Tensor
    release: torch.Tensor | None = None

    @property
    def exact(self) -> torch.Tensor:
        """Where the returned sample is the anchor's value (the mask, less the blended positions)."""
        return self.mask if self.release is None else self.mask & (self.release.to(self.mask.device) >= 1)

    @property
    def held_share(self) -> torch.Tensor:
        """Per position, the share of a composition's levels it is held for: 1 where exact, its release where
        blended, 0 where generated (how much of the anchor's own pixels a decoded position keeps)."""
        mask = self.mask.to(torch.float64)
        return mask if self.release is None else mask * self.release.to(self.mask.device)

    def held_at(self, level: int, first: int, num_levels: int) -> torch.Tensor:
        """The positions held at ``level`` of a composition that runs levels ``first .. num_levels``: a blended
        position with release r is held while ``level < first + ceil((num_levels - first) r)``."""
        if self.release is None:
            return self.mask
        until = first + torch.ceil((num_levels - first) * self.release.to(self.mask.device).double())
        return self.mask & (level < until)

    def place(self, sample: torch.Tensor) -> torch.Tensor:
        """Every anchored position set to its clean value, blended ones included (what the sequence builds on)."""
        return torch.where(self.mask.to(sample.device), self.values.to(sample).expand_as(sample), sample)

    def hold(self, sample: torch.Tensor) -> torch.Tensor:
        """The exactly anchored positions set to their clean values (blended ones keep what was generated)."""
        return torch.where(self.exact.to(sample.device), self.values.to(sample).expand_as(sample), sample)

    def inpaint(
        self, sample: torch.Tensor, level: int, scheduler: ResamplingScheduler, generator: Generator, first: int = 0
    ) -> torch.Tensor:
        """Replaces the positions held at ``level`` (of a composition started at ``first``) by the anchors
        forward-noised to ``level`` (matched noise)."""
        clean = self.values.to(sample).expand_as(sample)
        noisy = scheduler.add_noise(clean, level, generator)
        held = self.held_at(level, first, scheduler.num_steps)
        return torch.where(held.to(sample.device), noisy, sample)

    def blended(self, width: int, dims: Sequence[int], circular: Sequence[int] = ()) -> Anchors:
        """These anchors with a blend ``width`` positions deep along ``dims``: an anchored position ``d`` steps
        from the nearest generated one (d = 1 next to it) is held for ``d / (width + 1)`` of the levels and then
        re-rendered, so the anchor's border is generated with the content it meets instead of fixed against it
        (a ramp, as in differential diffusion: the deeper, the later it is released); positions deeper than
        ``width`` stay exact. ``circular``: the dims among ``dims`` that wrap (a 360-degree panorama's width).

        Raises:
            ValueError: if ``width`` is not an int >= 0, or a dim in ``circular`` is not in ``dims``.
        """
        if not isinstance(width, int) or isinstance(width, bool) or width < 0:
            raise ValueError(f"`width` must be an int >= 0 (anchored positions to blend), got {width!r}.")
        if not set(circular) <= set(dims):
            raise ValueError(f"`circular` {tuple(circular)} must be among `dims` {tuple(dims)}.")
        if width == 0:
            return self
        mask = self.mask.to(torch.bool)
        free = ~mask
        release = torch.ones(mask.shape, dtype=torch.float64, device=mask.device)
        for depth in range(1, width + 1):
            near = free.clone()
            for dim in dims:
                near = near | _shifted(free, dim, 1, dim in circular) | _shifted(free, dim, -1, dim in circular)
            ring = near & ~free  # anchored positions ``depth`` steps from generated content
            release = torch.where(ring, depth / (width + 1), release)
            free = near
        return Anchors(mask=self.mask, values=self.values, release=release)


def _shifted(x: torch.Tensor, dim: int, step: int, wrap: bool) -> torch.Tensor:
    """``x`` moved ``step`` along ``dim``: rolled when it wraps, else padded with False at the array's edge (the edge
    of a panorama or a video is no generated content)."""
    if wrap:
        return torch.roll(x, step, dims=dim)
    out = torch.zeros_like(x)
    n = x.shape[dim]
    if abs(step) >= n:
        return out
    if step > 0:
        out.narrow(dim, step, n - step).copy_(x.narrow(dim, 0, n - step))
    else:
        out.narrow(dim, 0, n + step).copy_(x.narrow(dim, -step, n + step))
    return out
