"""Window planning along one axis of a latent, and blend weights.

A long latent of ``length`` positions is covered by windows of ``window`` positions whose starts are ``stride``
apart. The last window sits flush with the end (shifted back, never shrunk), so every position is covered and every
window has the size the model was trained on. With ``circular=True`` the axis wraps around (360-degree panoramas):
windows run past the end and take their last positions from the start.

The merge of overlapping window predictions is the Bethe approximation of a chain factor graph (paper, Eq. 1 and
Eq. 3): the score of a shared variable is the average of the scores its windows give it. ``uniform`` weights give
exactly that average (with two-fold overlap each window has weight 0.5); ``feathered`` weights fall off linearly
towards a window's border, which hides seams when windows disagree.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

BLEND_MODES = ("uniform", "feathered")


@dataclass(frozen=True)
class WindowPlan:
    """Where the windows lie along one axis.

    Attributes:
        length: number of positions along the axis.
        window: positions per window.
        stride: distance between consecutive window starts (the last window may be closer to its neighbour).
        circular: whether the axis wraps around.
        starts: start offset of every window, ascending.
    """

    length: int
    window: int
    stride: int
    circular: bool
    starts: tuple[int, ...]

    @property
    def num_windows(self) -> int:
        return len(self.starts)

    @cached_property
    def index(self) -> torch.LongTensor:
        """`(num_windows, window)` positions along the axis that each window reads (wrapped when circular)."""
        starts = torch.tensor(self.starts, dtype=torch.long)
        idx = starts[:, None] + torch.arange(self.window, dtype=torch.long)[None, :]
        return idx % self.length if self.circular else idx

    def weights(self, blend: str = "uniform") -> torch.Tensor:
        """`(window,)` float64 blend weights of one window, all strictly positive.

        Args:
            blend: ``"uniform"`` (every position weight 1: the merge divides by the coverage count) or
                ``"feathered"`` (a linear ramp 1, 2, ..., peak, ..., 2, 1 so that window borders count least).
        """
        if blend == "uniform":
            return torch.ones(self.window, dtype=torch.float64)
        if blend == "feathered":
            pos = torch.arange(self.window, dtype=torch.float64)
            return torch.minimum(pos + 1, self.window - pos)
        raise ValueError(f"`blend` must be one of {BLEND_MODES}, got {blend!r}.")

    def coverage(self, blend: str = "uniform") -> torch.Tensor:
        """`(length,)` float64 sum of blend weights at every position (the merge's denominator)."""
        w = self.weights(blend).expand(self.num_windows, -1).reshape(-1)
        return torch.zeros(self.length, dtype=torch.float64).index_add_(0, self.index.reshape(-1), w)


def plan_windows(length: int, window: int, stride: int, circular: bool = False) -> WindowPlan:
    """Plans windows along one axis.

    Args:
        length: positions along the axis (e.g. latent width, latent frames).
        window: positions per window; at most ``length``.
        stride: distance between window starts; ``1 <= stride <= window`` (a larger stride leaves gaps).
        circular: wrap around the end of the axis. Then ``ceil(length / stride)`` windows start at
            ``0, stride, 2*stride, ...`` and the ones near the end read positions from the start.

    Returns:
        The plan. Non-circular plans start at ``0, stride, ...`` and end with one window flush with the end.

    Raises:
        ValueError: on a non-positive size, ``window > length``, ``stride <= 0`` or ``stride > window``.
    """
    for name, value in (("length", length), ("window", window), ("stride", stride)):
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"`{name}` must be an int, got {value!r} ({type(value).__name__}).")
    if length <= 0:
        raise ValueError(f"`length` must be positive, got {length}.")
    if window <= 0 or window > length:
        raise ValueError(f"`window` must be in [1, length={length}], got {window}.")
    if stride <= 0:
        raise ValueError(f"`stride` must be positive, got {stride}.")
    if stride > window:
        raise ValueError(
            f"`stride` must be at most `window`={window} (a larger stride leaves positions no window covers), "
            f"got {stride}."
        )
    if window == length:
        starts: list[int] = [0]
    elif circular:
        starts = list(range(0, length, stride))
    else:
        starts = list(range(0, length - window + 1, stride))
        if starts[-1] + window < length:
            starts.append(length - window)  # flush with the end: shifted back, never shrunk
    return WindowPlan(length=length, window=window, stride=stride, circular=bool(circular), starts=tuple(starts))


def shifted_tiling(length: int, window: int, shift: int, circular: bool = False) -> WindowPlan:
    """Non-overlapping windows whose grid is moved by ``shift`` (SpotDiffusion's composition).

    The tiles start at ``shift + k * window``. Without wrap-around the two ends, which no whole tile covers, get one
    window flush with each end (they overlap the neighbouring tile, and the merge averages there); with ``circular``
    the tiles wrap and, when ``window`` divides ``length``, never overlap. A seam at one shift is interior to a tile
    at the next, so seams are healed by later steps instead of averaged away by overlap (Frolov et al., 2024).

    Args:
        length: positions along the axis.
        window: positions per tile (at most ``length``).
        shift: offset of the tile grid, in ``[0, window)``.
        circular: wrap around the end of the axis.
    """
    if not isinstance(shift, int) or isinstance(shift, bool) or not 0 <= shift < window:
        raise ValueError(f"`shift` must be an int in [0, window={window}), got {shift!r}.")
    base = plan_windows(length, window, window, circular=circular)  # validates length and window
    if window == length:
        return base
    if circular:
        starts = sorted({(shift + k * window) % length for k in range(-(-length // window))})
    else:
        inner = range(shift, length - window + 1, window)
        starts = sorted({0, length - window, *inner})
    return WindowPlan(length=length, window=window, stride=window, circular=bool(circular), starts=tuple(starts))


def moved_overlap(length: int, window: int, stride: int, shift: int, circular: bool = False) -> WindowPlan:
    """Overlapping windows at ``stride`` whose grid is moved by ``shift`` (the harmonisation pass with
    ``moving_windows``: a new shift at every evaluation).

    The windows start at ``shift + k * stride``; without wrap-around one window flush with each end covers what the
    moved grid leaves out there. A fixed grid puts every window's border, where a network trained on whole windows
    is least accurate, at the same positions at every step, and those are the plan's seams; a moving grid spreads
    the borders over every position, so no position is a border at more than its share of the steps.

    Args:
        length: positions along the axis.
        window: positions per window (at most ``length``).
        stride: distance between window starts, in ``[1, window]``.
        shift: offset of the grid, in ``[0, stride)``.
        circular: wrap around the end of the axis.
    """
    base = plan_windows(length, window, stride, circular=circular)  # validates length, window and stride
    if not isinstance(shift, int) or isinstance(shift, bool) or not 0 <= shift < stride:
        raise ValueError(f"`shift` must be an int in [0, stride={stride}), got {shift!r}.")
    if shift == 0 or window == length:
        return base
    if circular:
        starts = sorted({(shift + k * stride) % length for k in range(-(-length // stride))})
    else:
        starts = sorted({0, length - window, *range(shift, length - window + 1, stride)})
    return WindowPlan(length=length, window=window, stride=stride, circular=bool(circular), starts=tuple(starts))


def owner_windows(plan: WindowPlan) -> torch.LongTensor:
    """`(length,)` the window each position belongs to when a sample is cut into one segment per window.

    A position belongs to the window whose centre is nearest (cyclic distance on circular axes), i.e. consecutive
    windows hand over in the middle of their overlap. Used to splice candidates window by window.
    """
    pos = torch.arange(plan.length, dtype=torch.float64) + 0.5
    centres = torch.tensor(plan.starts, dtype=torch.float64) + plan.window / 2
    dist = (pos[:, None] - centres[None, :]).abs()
    if plan.circular:
        dist = torch.minimum(dist, plan.length - dist)
    return dist.argmin(dim=1)


def chain_overlaps(plan: WindowPlan) -> list[tuple[int, int, int]]:
    """For each consecutive pair of windows ``(m, m + 1)`` (and ``(M - 1, 0)`` on circular axes), the overlap as
    ``(offset, size, pair_index)``: window ``m`` reads the shared positions at local ``[offset, offset + size)`` and
    the next window at local ``[0, size)``. Pairs that do not overlap have ``size == 0``."""
    out = []
    m_count = plan.num_windows
    pairs = m_count if plan.circular and m_count > 1 else m_count - 1
    for m in range(pairs):
        offset = (plan.starts[(m + 1) % m_count] - plan.starts[m]) % plan.length
        out.append((offset, max(0, plan.window - offset), m))
    return out
