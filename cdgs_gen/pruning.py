"""Inversion-curvature pruning (paper Sec. 3.1, Eq. 4; appendix "Pruning objective via DDIM inversion").

A candidate's Tweedie estimate x0 is cut into windows; each window is inverted with deterministic DDIM for P steps
*with the model*::

    x_k / sqrt(abar_k) = x_{k-1} / sqrt(abar_{k-1}) + (delta_k - delta_{k-1}) * eps_theta(x_{k-1}, tau_k),
    delta = sqrt((1 - abar) / abar),

over the sampling scheduler's own noise levels, from the clean end upwards (``abar_0 = 1``). On a flow-matching
schedule this is the inversion along the deterministic flow: one Euler step of the flow,
``x_s' = x_s + (s' - s) v = (1 - s') x0 + s' eps``, is the same step written in the flow's scale, so the path is
taken in VP coordinates and each model input is scaled to the flow sample (:func:`model_input_scale`).

A window near a mode of the window distribution follows a smooth path; a window that averages modes needs sharp
turns to be pulled back into the distribution, so its curvature ``g = sum_k ||eps_k - eps_{k-1}||_2`` is high
(Eq. 4). Only the first P steps are taken: the turns happen early and the path settles once the noise dominates
(paper appendix: P = T/2, or the first 20% of a 100-step inversion).

A candidate's score aggregates its windows' g; lower is better. ``"sum"`` is the paper's ``-log prod_m exp(-g_m)``;
``"mean"`` ranks identically within a population (all candidates have the same windows) but keeps numbers
comparable across panorama sizes; ``"max"`` ranks by the single worst window.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from .compositor import WindowRows
from .resampling import convert_model_output, model_input_scale
from .windows import WindowPlan, chain_overlaps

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
        prediction_type: the model's output type (``epsilon``, ``v_prediction``, ``sample`` or ``flow_prediction``).

    Returns:
        `(N,)` float32 curvature ``sum_{k>=2} ||eps_k - eps_{k-1}||_2`` (Eq. 4), one model call batch per step.
        With one level the path has one leg, from the clean end, where the noise is zero (``eps_0 = 0``):
        ``||eps_1||``, the model's noise estimate on the clean window itself (the few-step default's score).
    """
    if len(abars) != len(timesteps) or len(abars) < 1:
        raise ValueError(
            f"inversion needs at least 1 level with one timestep each, got {len(abars)} levels and "
            f"{len(timesteps)} timesteps."
        )
    model_dtype = clean_windows.dtype
    x = clean_windows.float()
    prev_abar, prev_eps = 1.0, None
    curvature = torch.zeros(x.shape[0], dtype=torch.float32, device=x.device)
    for abar, t in zip(abars, timesteps):
        abar = float(abar)
        model_in = x * model_input_scale(abar, prediction_type)
        out = evaluate(model_in.to(model_dtype), t, rows).float()
        eps = convert_model_output(out, model_in, abar, prediction_type)[1]
        if prev_eps is not None:
            curvature += (eps - prev_eps).flatten(1).norm(dim=1)
        delta = math.sqrt((1 - abar) / abar)
        prev_delta = math.sqrt((1 - prev_abar) / prev_abar)
        x = math.sqrt(abar) * (x / math.sqrt(prev_abar) + (delta - prev_delta) * eps)
        prev_abar, prev_eps = abar, eps
    if len(abars) == 1:  # one leg, from eps_0 = 0 at the clean end
        curvature = prev_eps.flatten(1).norm(dim=1)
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


def refill_counts(population: int, num_elites: int) -> list[int]:
    """Copies per elite when ``num_elites`` elites refill ``population`` slots: floor or ceil of B/K, best first."""
    base, extra = divmod(population, num_elites)
    return [base + (1 if k < extra else 0) for k in range(num_elites)]


def refill_copies(population: int, num_elites: int, groups: int, device=None) -> torch.BoolTensor:
    """`(G * B,)` True for every refilled row that is not the first copy of its elite (the rows that must diverge),
    in the order :func:`refill_index` builds the population."""
    counts = torch.tensor(refill_counts(population, num_elites), device=device)
    first = torch.zeros(population, dtype=torch.bool, device=device)
    first[torch.cumsum(counts, 0) - counts] = True
    return (~first).repeat(groups)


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


# -- selection by window: splice candidates along the chain ---------------------------------------------------------


def overlap_costs(window_x0: torch.Tensor, plan: WindowPlan, axis: int, groups: int, candidates: int) -> torch.Tensor:
    """Disagreement of consecutive windows on their overlaps, between every pair of candidates of a group.

    Args:
        window_x0: `(G * B * M_other * M, *window_shape)` per-window Tweedie estimates, rows ordered as the
            compositor splits (candidate-major, then the other axes' windows, then the chain's windows fastest).
        plan: the chain axis' plan (M windows).
        axis: the chain's axis inside a window (the full latent's axis minus one).
        groups: G prompt groups.
        candidates: B candidates per group.

    Returns:
        `(G, P, B, B)` float64: entry ``[g, p, a, b]`` is the mean squared difference, over the ``p``-th overlap
        (see :func:`~cdgs_gen.windows.chain_overlaps`), between window ``m`` of candidate ``a`` and window ``m + 1``
        of candidate ``b``. The diagonal ``a == b`` is each candidate's own overlap disagreement: free (no model call)
        and high where neighbouring windows pull towards different modes; off the diagonal it is the cost of
        splicing ``a``'s segment to ``b``'s. Pairs of windows that do not overlap cost 0.
    """
    m = plan.num_windows
    x = window_x0.double().reshape(groups, candidates, -1, m, *window_x0.shape[1:])  # (G, B, M_other, M, *window)
    costs = []
    for offset, size, pair in chain_overlaps(plan):
        if size == 0:
            costs.append(x.new_zeros(groups, candidates, candidates))
            continue
        left = x[:, :, :, pair].narrow(axis + 3, offset, size).flatten(2)  # (G, B, F)
        right = x[:, :, :, (pair + 1) % m].narrow(axis + 3, 0, size).flatten(2)
        sq = (left**2).sum(-1)[:, :, None] + (right**2).sum(-1)[:, None, :] - 2 * left @ right.transpose(1, 2)
        costs.append(sq.clamp(min=0) / left.shape[-1])
    if not costs:  # a single window: nothing to disagree about
        return x.new_zeros(groups, 0, candidates, candidates)
    return torch.stack(costs, dim=1)


def own_disagreement(costs: torch.Tensor) -> torch.Tensor:
    """`(G, P, B, B)` overlap costs -> `(G, B)` each candidate's summed own disagreement (the free score)."""
    return costs.diagonal(dim1=-2, dim2=-1).sum(dim=1)


def splice_paths(
    unary: torch.Tensor, costs: torch.Tensor, circular: bool = False
) -> tuple[torch.LongTensor, torch.Tensor]:
    """Best splice of a population along a chain of windows, by dynamic programming (Viterbi).

    A path picks one candidate per window; its cost is the sum of the picked windows' ``unary`` scores plus, for
    each consecutive pair, the overlap cost between the two picked windows (``costs[g, p, a, b]``; staying on one
    candidate pays that candidate's own disagreement, switching pays the splice). The search is linear in the number
    of windows M (O(M B^2)), where choosing whole candidates needs one candidate that is right in every window at
    once, a chance that falls geometrically with M.

    Args:
        unary: `(G, B, M)` per-window scores (lower is better; zeros when only the overlaps are scored).
        costs: `(G, P, B, B)` from :func:`overlap_costs`; P = M - 1, or M on circular chains (the pair (M-1, 0)
            closes the loop).
        circular: the chain closes on itself.

    Returns:
        ``paths`` `(G, B, M)` long and ``total`` `(G, B)`: for every end candidate ``b`` the cheapest path that
        ends there (circular: that starts and ends consistently), and its cost. Sort ``total`` to rank them.
    """
    g, b, m = unary.shape
    if circular and m > 1:
        # fix the first window's candidate s, run the open chain, close the loop with pair (M-1 -> 0); keep, for each
        # end candidate, the best start. B open-chain programmes of O(M B^2) each.
        best_total = torch.full((g, b), float("inf"), dtype=unary.dtype, device=unary.device)
        best_paths = torch.zeros(g, b, m, dtype=torch.long, device=unary.device)
        for start in range(b):
            first = torch.full_like(unary[:, :, 0], float("inf"))
            first[:, start] = unary[:, start, 0]
            paths, total = _viterbi(unary, costs[:, : m - 1], first)
            total = total + costs[:, m - 1, :, start]
            better = total < best_total
            best_total = torch.where(better, total, best_total)
            best_paths = torch.where(better[..., None], paths, best_paths)
        return best_paths, best_total
    return _viterbi(unary, costs, unary[:, :, 0])


def _viterbi(unary: torch.Tensor, costs: torch.Tensor, first: torch.Tensor):
    g, b, m = unary.shape
    total = first.clone()
    back = []
    for k in range(1, m):
        cand = total[:, :, None] + costs[:, k - 1]  # (G, from, to)
        total, arg = cand.min(dim=1)
        total = total + unary[:, :, k]
        back.append(arg)
    paths = torch.zeros(g, b, m, dtype=torch.long, device=unary.device)
    cur = torch.arange(b, device=unary.device).expand(g, b)
    paths[:, :, m - 1] = cur
    for k in range(m - 1, 0, -1):
        cur = torch.gather(back[k - 1], 1, cur)
        paths[:, :, k - 1] = cur
    return paths, total


def select_paths(paths: torch.LongTensor, total: torch.Tensor, num_paths: int) -> torch.LongTensor:
    """`(G, B, M)` paths and `(G, B)` costs -> `(G, K, M)` the K cheapest *distinct* paths, best first (when fewer
    than K are distinct, the cheapest are repeated so every group keeps K)."""
    g = paths.shape[0]
    order = torch.sort(total, dim=1, stable=True).indices
    chosen = []
    for gi in range(g):
        seen, picked = set(), []
        for j in order[gi].tolist():
            key = tuple(paths[gi, j].tolist())
            if key not in seen:
                seen.add(key)
                picked.append(j)
            if len(picked) == num_paths:
                break
        while len(picked) < num_paths:
            picked.append(picked[len(picked) % max(1, len(seen))])
        chosen.append(paths[gi, picked])
    return torch.stack(chosen)


def splice(
    latents: torch.Tensor, paths: torch.LongTensor, owner: torch.LongTensor, axis: int, candidates: int
) -> torch.Tensor:
    """Builds spliced candidates: position ``p`` of path ``k`` comes from candidate ``paths[g, k, owner[p]]``.

    Args:
        latents: `(G * B, *S)` the population (group-major).
        paths: `(G, K, M)` candidate per window (indices within the group).
        owner: `(L,)` the window each position of the chain axis belongs to (:func:`~cdgs_gen.windows.owner_windows`).
        axis: the chain axis of ``latents`` (>= 1).
        candidates: B.

    Returns:
        `(G * K, *S)` spliced latents.
    """
    g, k, _ = paths.shape
    owner = owner.to(paths.device)
    source = paths[:, :, owner]  # (G, K, L): candidate per position
    source = source + torch.arange(g, device=paths.device)[:, None, None] * candidates
    moved = latents.movedim(axis, 1)  # (N, L, ...)
    pos = torch.arange(moved.shape[1], device=latents.device)
    out = moved[source.reshape(g * k, -1), pos[None, :]]  # (G*K, L, ...)
    return out.movedim(1, axis)


def distinct_elites(scores: torch.Tensor, latents: torch.Tensor, num_elites: int) -> torch.LongTensor:
    """`(G, B)` scores -> `(G, K)` indices of the K best (lowest) per group, best first (ties keep the lower index),
    where a candidate bit-identical to a better one takes no elite slot while distinct
    candidates remain (copies of one elite must not crowd out the others). ``latents`` `(G * B, ...)` are the
    candidates, or any per-candidate key that is equal exactly for copies (the search passes :func:`row_digest`)."""
    groups, b = scores.shape
    order = torch.sort(scores, dim=1, stable=True).indices
    flat = latents.reshape(groups, b, -1)
    chosen = []
    for gi in range(groups):
        picked, dupes = [], []
        for j in order[gi].tolist():
            if any(torch.equal(flat[gi, j], flat[gi, q]) for q in picked):
                dupes.append(j)
            else:
                picked.append(j)
        chosen.append((picked + dupes)[:num_elites])
    return torch.tensor(chosen, dtype=torch.long, device=scores.device)


_DIGEST_WEIGHTS: dict = {}


def row_digest(rows: torch.Tensor) -> torch.LongTensor:
    """`(N, ...)` -> `(N, 2)` int64: two 64-bit hashes of each row's bytes, equal for bit-identical rows and, for
    different rows, equal with probability about 2^-128. Integer arithmetic wraps modulo 2^64 and is associative, so
    the digest is the same on any device and under any summation order (a parallel search compares candidates held
    by different processes through it)."""
    flat = rows.detach().reshape(rows.shape[0], -1)
    width = flat.element_size()
    as_int = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}[width]
    values = flat.contiguous().view(as_int).to(torch.int64)
    key = (values.shape[1], str(values.device))
    if key not in _DIGEST_WEIGHTS:
        g = torch.Generator().manual_seed(0x5EED)
        weights = torch.randint(-(2**62), 2**62, (2, values.shape[1]), generator=g, dtype=torch.int64) * 2 + 1
        _DIGEST_WEIGHTS[key] = weights.to(values.device)
    weights = _DIGEST_WEIGHTS[key]
    return torch.stack([(values * weights[0]).sum(1), (values * weights[1]).sum(1)], dim=1)
