"""Inversion-curvature pruning (paper Sec. 3.1, Eq. 4; appendix "Pruning objective via DDIM inversion").

A candidate's Tweedie estimate x0 is cut into windows; each window is inverted with deterministic DDIM for P steps
*with the model*::

    x_k / sqrt(abar_k) = x_{k-1} / sqrt(abar_{k-1}) + (delta_k - delta_{k-1}) * eps_theta(x_{k-1}, tau_k),
    delta = sqrt((1 - abar) / abar),

over the sampling scheduler's own noise levels, from the clean end upwards (``abar_0 = 1``). A window near a mode of
the window distribution follows a smooth path; a window that averages modes needs sharp turns to be pulled back into
the distribution, so its curvature ``g = sum_k ||eps_k - eps_{k-1}||_2`` is high (Eq. 4). Only the first P steps are
taken: the turns happen early and the path settles once the noise dominates (paper appendix: P = T/2, or the first
20% of a 100-step inversion).

A candidate's score aggregates its windows' g; lower is better. ``"sum"`` is the paper's ``-log prod_m exp(-g_m)``;
``"mean"`` ranks identically within a population (all candidates have the same windows) but keeps numbers
comparable across panorama sizes; ``"max"`` ranks by the single worst window.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from .compositor import WindowRows
from .resampling import convert_model_output

SCORE_AGGREGATIONS = ("sum", "mean", "max")

Evaluate = Callable[[torch.Tensor, torch.Tensor, WindowRows], torch.Tensor]


def inversion_curvature(
    evaluate: Evaluate,
    clean_windows: torch.Tensor,
    rows: WindowRows,
    abars: Sequence[float],
    timesteps: Sequence,
    prediction_type: str = "epsilon",
) -> torch.Tensor:
    """Curvature of the deterministic DDIM inversion path of each window.

    Args:
        evaluate: batched window model, ``evaluate(windows, t, rows) -> model_output`` (e.g. a compositor's
            :meth:`~cdgs_gen.compositor.WindowCompositor.evaluate` bound to a predictor).
        clean_windows: `(N, *window_shape)` clean windows (Tweedie estimates), any range.
        rows: identity of the N rows (passed through to the model).
        abars: VP noise levels of the P inversion steps, increasing noise (``abar`` decreasing), all in (0, 1).
        timesteps: the model timesteps of those levels, same length.
        prediction_type: the model's output type (``epsilon``, ``v_prediction`` or ``sample``).

    Returns:
        `(N,)` float32 curvature ``sum_{k>=2} ||eps_k - eps_{k-1}||_2`` (Eq. 4), one model call batch per step.
    """
    if len(abars) != len(timesteps) or len(abars) < 2:
        raise ValueError(
            f"inversion needs at least 2 levels with one timestep each, got {len(abars)} levels and "
            f"{len(timesteps)} timesteps."
        )
    model_dtype = clean_windows.dtype
    x = clean_windows.float()
    prev_abar, prev_eps = 1.0, None
    curvature = torch.zeros(x.shape[0], dtype=torch.float32, device=x.device)
    for abar, t in zip(abars, timesteps):
        abar = float(abar)
        out = evaluate(x.to(model_dtype), t, rows).float()
        eps = convert_model_output(out, x, abar, prediction_type)[1]
        if prev_eps is not None:
            curvature += (eps - prev_eps).flatten(1).norm(dim=1)
        delta = math.sqrt((1 - abar) / abar)
        prev_delta = math.sqrt((1 - prev_abar) / prev_abar)
        x = math.sqrt(abar) * (x / math.sqrt(prev_abar) + (delta - prev_delta) * eps)
        prev_abar, prev_eps = abar, eps
    return curvature


def aggregate_scores(window_scores: torch.Tensor, aggregation: str = "sum") -> torch.Tensor:
    """`(B, M)` per-window curvature -> `(B,)` candidate score (lower is better)."""
    if aggregation == "sum":
        return window_scores.sum(dim=1)
    if aggregation == "mean":
        return window_scores.mean(dim=1)
    if aggregation == "max":
        return window_scores.amax(dim=1)
    raise ValueError(f"`score_aggregation` must be one of {SCORE_AGGREGATIONS}, got {aggregation!r}.")


def select_elites(scores: torch.Tensor, num_elites: int) -> torch.LongTensor:
    """`(G, B)` scores -> `(G, K)` indices of the K best (lowest) per group, best first; ties keep the lower index."""
    if not 1 <= num_elites <= scores.shape[1]:
        raise ValueError(f"`num_elites` must be in [1, {scores.shape[1]}], got {num_elites}.")
    order = torch.sort(scores, dim=1, stable=True).indices
    return order[:, :num_elites]


def refill_counts(population: int, num_elites: int) -> list[int]:
    """Copies per elite when ``num_elites`` elites refill ``population`` slots: floor or ceil of B/K, best first."""
    base, extra = divmod(population, num_elites)
    return [base + (1 if k < extra else 0) for k in range(num_elites)]


def refill_index(elites: torch.LongTensor, population: int) -> torch.LongTensor:
    """`(G, K)` elite indices -> `(G * B,)` flat source index that rebuilds every group's population.

    Each elite is copied floor(B/K) or ceil(B/K) times (the better ones get the extra copies), contiguously and best
    first; the copies then diverge through the fresh noise of the next steps.
    """
    groups, k = elites.shape
    counts = torch.tensor(refill_counts(population, k), device=elites.device)
    per_group = elites.repeat_interleave(counts, dim=1)  # (G, B)
    offsets = torch.arange(groups, device=elites.device)[:, None] * population
    return (per_group + offsets).reshape(-1)
