"""The harmonisation pass and what it renders: after the sequential search has fixed the layout, finished candidates
are forward-noised to a level and finished by the parallel composition (an SDEdit of the composite), so every
position is again the average of the windows covering it and the seams the sequence left are denoised away. It
renders every candidate before the final ranking (``harmonize_population``), the ranked outputs, or best first
(``harmonize_tolerance``: the winner, and the next candidate only when the pass flipped a decision the search made)."""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from .compositor import WindowCompositor, WindowPredictor
from .config import CDGSConfig
from .overlap import parallel_steps
from .population import Anchors, Population, SearchHooks, SearchResult, curvature, default_progress, finish
from .pruning import aggregate_scores
from .resampling import Generator, ResamplingScheduler
from .windows import plan_windows


def _harmonize_and_finish(
    predict, clean, level, scheduler, compositor, config, generator, anchors, hooks, pop, bar, history, ranking=None
) -> SearchResult:
    """The harmonisation pass and the final ranking, in the order ``harmonize_population`` says: every candidate
    harmonised, then ranked (the ranking sees the pass's outcome), or the ranked outputs harmonised (each returned row
    keeps its candidate's generator and conditioning). ``ranking``: `(N,)` scores already measured (the prunes'),
    used instead of a final inversion."""
    groups = clean.shape[0] // config.population
    # the step callback sees the pass's steps (diffusers' meaning: one call per denoising step); the estimate hook
    # keeps its sequential meaning (one call per finished window)
    hooks = replace(hooks, estimate_callback=None)

    def run(pass_predict, latents, pass_generator):
        return harmonization_pass(
            pass_predict,
            latents,
            level,
            scheduler,
            compositor,
            config,
            pass_generator,
            anchors,
            hooks,
            pop,
            bar,
            history,
            step_offset=compositor.num_windows * scheduler.num_steps - level,
        )

    if config.harmonize_population:
        # after an interrupt: the pass's latents at its step, as the step callback last saw them
        harmonized, interrupted = run(predict, clean, generator)
        score = hooks.score_predict
        return finish(score, harmonized, scheduler, compositor, config, groups, history, pop, interrupted, ranking)
    k = config.num_outputs
    if config.renders_best_first:
        tail = (scheduler, compositor, config, generator, hooks, pop, bar, history, ranking, anchors)
        return _render_best_first(run, predict, clean, *tail)
    rendered = config.rendered_candidates  # the best R of the search's ranking go through the pass
    top = config.replace(num_outputs=rendered)
    result = finish(hooks.score_predict, clean, scheduler, compositor, top, groups, history, pop, scores=ranking)
    offsets = torch.arange(groups, device=result.population_index.device)[:, None] * config.population
    picked = (result.population_index + offsets).reshape(-1)  # each rendered row's population row
    if isinstance(generator, list):
        generator = [generator[j] for j in picked.tolist()]
    latents, interrupted = run(_rows_named(predict, picked), result.latents, generator)
    if interrupted:  # the rendered rows at the pass's step, as the step callback last saw them; the best k of each
        whole = pop.everywhere(latents, torch.arange(latents.shape[0], device=latents.device))
        return _best_first(replace(result, latents=whole), k)
    if rendered == k:
        # a parallel search rendered each row on the process that owns it: every process gets every row
        whole = pop.everywhere(latents, torch.arange(latents.shape[0], device=latents.device))
        return replace(result, latents=whole, stats=pop.total(compositor.stats))
    # the R rendered candidates ranked again by inversion: the pass can still leave one window out of distribution
    ranked = config.replace(num_candidates=rendered, rank_by="inversion", harmonize_candidates=None)
    shared = compositor.share_candidates
    if compositor.share is not None:  # every process holds the rendered rows: the model work splits them by row
        compositor.share_candidates = latents.shape[0]
    try:
        score = _rows_named(hooks.score_predict, picked)
        rendered_rows = Population(pop.share, latents.shape[0])  # owned by row, as the pass split them
        final = finish(score, latents, scheduler, compositor, ranked, groups, history, rendered_rows)
    finally:
        compositor.share_candidates = shared
    index = torch.gather(result.population_index, 1, final.population_index)
    return replace(final, population_index=index, stats=pop.total(compositor.stats))


def _render_best_first(
    run, predict, clean, scheduler, compositor, config, generator, hooks, pop, bar, history, ranking, anchors
) -> SearchResult:
    """Best-first rendering (``harmonize_tolerance`` set): the best ``num_outputs`` of the search's ranking go through
    the pass, and each rendered candidate is scored again the way the ranking scored it. A pass that flipped a
    decision the search had made (a chain link, a style) leaves a window out of distribution, and its score jumps:
    while fewer than ``num_outputs`` rendered candidates of a group kept their score within ``harmonize_tolerance``
    times their score before the pass, the group's next-best candidate is rendered too, at most
    ``harmonize_candidates`` (default B) in all. The best ``num_outputs`` rendered ones (by their new score) return.
    A pass that keeps the search's decisions costs one render per output; the price of a flip is one more."""
    groups, k, b = clean.shape[0] // config.population, config.num_outputs, config.population
    limit = config.rendered_candidates
    top = config.replace(num_outputs=limit, final_scoring="always")  # every candidate's score, best first
    result = finish(hooks.score_predict, clean, scheduler, compositor, top, groups, history, pop, scores=ranking)
    before = result.scores.double()
    shape = clean.shape[1:]
    latents = result.latents.reshape(groups, limit, *shape).clone()
    after = torch.full_like(before, math.inf)
    renders = [(g, j) for g in range(groups) for j in range(k)]
    while renders:
        where = torch.tensor(renders, device=before.device)
        picked = result.population_index[where[:, 0], where[:, 1]] + where[:, 0] * b  # each row's population row
        rows_generator = [generator[j] for j in picked.tolist()] if isinstance(generator, list) else generator
        x, interrupted = run(_rows_named(predict, picked), latents[where[:, 0], where[:, 1]], rows_generator)
        # a parallel search rendered each row on the process that owns it: every process gets every row
        x = pop.everywhere(x, torch.arange(x.shape[0], device=x.device))
        latents[where[:, 0], where[:, 1]] = x
        if interrupted:  # this round's rows at the pass's step, as the step callback last saw them, unranked
            shown = after.clone()
            shown[where[:, 0], where[:, 1]] = -math.inf
            order = torch.sort(shown, dim=1, stable=True).indices[:, :k]
            return _rows_in_order(result, latents, order, None, pop.total(compositor.stats))
        scored = _rendered_scores(hooks.score_predict, x, picked, scheduler, compositor, config, pop, anchors)
        after[where[:, 0], where[:, 1]] = scored
        kept = (after <= config.harmonize_tolerance * before).sum(dim=1)
        nxt = int(where[:, 1].max()) + 1
        renders = [(g, nxt) for g in range(groups) if nxt < limit and int(kept[g]) < k]
        if renders and hasattr(bar, "total") and bar.total is not None:  # the re-render's steps join the bar
            bar.total += scheduler.num_steps - config.harmonize_level(scheduler.num_steps)
            bar.refresh()
    order = torch.sort(after, dim=1, stable=True).indices[:, :k]
    return _rows_in_order(result, latents, order, torch.gather(after, 1, order), pop.total(compositor.stats))


def _rendered_scores(score_predict, x, picked, scheduler, compositor, config, pop, anchors) -> torch.Tensor:
    """`(n,)` scores of rendered rows ``x`` (standing for population rows ``picked``), measured as the search's
    ranking measured its candidates: the curvature (Eq. 4) of every window the search scored -- all but those held
    throughout by ``anchors``, which it skipped (scoring them here would put a photo's own curvature into the
    score after the pass and not into the one before, and make the tolerance fire on the photo) -- at the prunes'
    levels (``rank_by="prunes"``) or the final ranking's, aggregated by ``score_aggregation``; whole on every
    process."""
    shared = compositor.share_candidates
    if compositor.share is not None:  # every process holds the rendered rows: the model work splits them by row
        compositor.share_candidates = x.shape[0]
    try:
        phase = "prune" if config.rank_by == "prunes" else "final"
        n, m = x.shape[0], compositor.num_windows
        windows, rows = compositor.split(x), compositor.rows(n, x.device)
        scored = torch.ones(m, dtype=torch.bool, device=x.device)
        if anchors is not None and config.rank_by == "prunes":
            held = compositor.split(anchors.mask.to(x.device).expand_as(x)).reshape(n, m, -1)
            scored = ~held.all(dim=2).all(dim=0)
        keep = scored.repeat(n).nonzero().flatten()
        named = _rows_named(score_predict, picked)
        g = curvature(named, windows[keep], rows.select(keep), scheduler, compositor, config, phase, count_as="final")
        local = aggregate_scores(g.reshape(n, int(scored.sum())).double(), config.score_aggregation)
        return Population(pop.share, x.shape[0]).gather(local)
    finally:
        compositor.share_candidates = shared


def _rows_in_order(result: SearchResult, latents: torch.Tensor, order, scores, stats) -> SearchResult:
    """Each group's rendered candidates `latents` `(G, R, *S)` in ``order`` `(G, k)`."""
    groups, limit = latents.shape[:2]
    flat = latents.reshape(groups, limit, -1)
    out = torch.gather(flat, 1, order[..., None].expand(-1, -1, flat.shape[2])).reshape(-1, *latents.shape[2:])
    index = torch.gather(result.population_index, 1, order)
    return replace(result, latents=out, scores=scores, population_index=index, stats=stats)


def _rows_named(predict, picked: torch.LongTensor):
    """``predict`` for rows that stand for population rows ``picked`` (the model's conditioning is chosen by
    population row, prompt group = row // B): each row is named as its own."""

    def named(windows, t, window_rows):
        own = picked.to(windows.device)[window_rows.sample_index]
        return predict(windows, t, replace(window_rows, sample_index=own))

    return named


def _best_first(result: SearchResult, k: int) -> SearchResult:
    """The first ``k`` of each group's best-first rows."""
    groups, r = result.population_index.shape
    if r == k:
        return result
    shape = result.latents.shape[1:]
    latents = result.latents.reshape(groups, r, *shape)[:, :k].reshape(-1, *shape)
    scores = None if result.scores is None else result.scores[:, :k]
    return replace(result, latents=latents, scores=scores, population_index=result.population_index[:, :k])


def harmonization_pass(
    predict, clean, level, scheduler, compositor, config, generator, anchors, hooks, pop, bar, history, step_offset=0
) -> tuple[torch.Tensor, bool]:
    """Forward-noise finished latents to ``level`` with the exact kernel from the clean end (one draw at their full
    shape), then finish them with the parallel composition of :meth:`CDGSConfig.harmonization` at
    ``harmonize_stride``. Returns the latents and whether ``interrupt`` stopped the pass."""
    pass_config = config.harmonization().replace(num_candidates=1, num_outputs=1)
    pass_compositor = _harmonization_compositor(compositor, config)
    shared = pass_compositor.share_candidates
    if shared is not None:  # a parallel search splits these rows by row
        pass_compositor.share_candidates = clean.shape[0]
    scheduler.reset_history()
    x = scheduler.add_noise(clean, level, generator)
    hooks.schedule_started(level)
    try:
        return parallel_steps(
            predict,
            x,
            level,
            scheduler,
            pass_compositor,
            pass_config,
            generator,
            anchors,
            hooks,
            pop,
            bar,
            history,
            step_offset=step_offset,
            phase="harmonise",
        )
    finally:
        pass_compositor.share_candidates = shared


def harmonize(
    predict: WindowPredictor,
    latents: torch.Tensor,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    config: CDGSConfig | None = None,
    generator: Generator = None,
    anchors: Anchors | None = None,
) -> torch.Tensor:
    """The harmonisation pass on its own: finished latents `(N, *S)` (clean, e.g. a composite made elsewhere) are
    forward-noised to ``config``'s ``harmonize_from`` level and finished by the parallel composition with
    ``harmonize_resample``, ``harmonize_stride`` and ``blend`` (see :class:`CDGSConfig`). Returns `(N, *S)` clean
    latents. On a seamless sample the pass is a draw from (approximately) the same distribution near it; on a seamed
    one it averages the overlaps where the seams were.

    Raises:
        ValueError: if ``config`` asks for no pass (``harmonize_from=1``).
    """
    config = config or CDGSConfig()
    level = config.harmonize_level(scheduler.num_steps)
    if level is None:
        raise ValueError(
            f"`harmonize_from` must be below 1 for a harmonisation pass, got {config.effective_harmonize_from!r}."
        )
    hooks = SearchHooks(progress_bar=default_progress, score_predict=predict)
    pop = Population(None, latents.shape[0])
    run = compositor.for_run()  # the caller's compositor is left as it was
    with default_progress(scheduler.num_steps - level) as bar:
        out, _ = harmonization_pass(
            predict, latents, level, scheduler, run, config, generator, anchors, hooks, pop, bar, None
        )
    return out


def _harmonization_compositor(compositor: WindowCompositor, config: CDGSConfig) -> WindowCompositor:
    """The compositor of the harmonisation pass: the plan's, or re-planned at ``harmonize_stride`` along the chain."""
    axis = compositor.chain_axis
    plan = compositor.plans[axis]
    stride = config.harmonize_stride or max(1, plan.window // 4)
    if stride == plan.stride:
        return compositor
    if stride > plan.window:
        raise ValueError(f"`harmonize_stride` must be at most the window ({plan.window}), got {stride}.")
    return compositor.with_plan(axis, plan_windows(plan.length, plan.window, stride, circular=plan.circular))
