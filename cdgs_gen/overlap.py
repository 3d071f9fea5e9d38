"""The parallel compositions (``"overlap"``, MultiDiffusion, and ``"spot"``, SpotDiffusion): every window at every
step, resampled U(t) times and pruned between ``exploration_end`` and ``pruning_end`` (paper Algorithms 1 and 2)."""

from __future__ import annotations

import torch

from .anchors import Anchors
from .compositor import WindowCompositor
from .config import COMPOSITIONS, METHODS, CDGSConfig  # noqa: F401  (re-exported: the search's names)
from .multiscale import apply_global_view, global_view_weight
from .population import SearchResult, StepRecord, finish, score_candidates
from .pruning import (
    aggregate_scores,
    distinct_elites,
    overlap_costs,
    own_disagreement,
    refill_copies,
    refill_counts,
    refill_index,
    select_paths,
    splice,
    splice_paths,
)
from .reconstruction import guided_compose
from .resampling import (
    ResamplingScheduler,
)
from .windows import moved_overlap, owner_windows, plan_windows, shifted_tiling

# Weyl sequence step for SpotDiffusion shifts: equidistributed over [0, 1) and reproducible without drawing randomness
# from the caller's generator (which would change every other method's noise stream).
_GOLDEN = 0.6180339887498949
# the overlap of a moving grid's last evaluation (windows per position): see _Composer._moved
FINAL_OVERLAP = 16


class _Composer:
    """The composed model output of one evaluation: overlapping windows, SpotDiffusion's shifted tiles (a new shift
    at every evaluation, resampling iterations included) or, with ``moving_windows``, the overlapping grid moved at
    every evaluation; plus the global view while it is on."""

    def __init__(self, compositor: WindowCompositor, scheduler: ResamplingScheduler, config: CDGSConfig):
        self.base = compositor.with_blend(config.blend or "uniform")
        self.scheduler = scheduler
        self.config = config
        self.spot = config.effective_composition == "spot"
        self.moving = bool(config.moving_windows) and not self.spot
        self.count = 0
        self._replanned: dict[tuple, WindowCompositor] = {}  # one compositor per plan used (shifts repeat)

    def _next_shift(self, span: int) -> int:
        """The next offset in [0, span) of the Weyl sequence (one per evaluation that moves its grid)."""
        shift = int((self.count * _GOLDEN) % 1.0 * span)
        self.count += 1
        return shift

    def _replan(self, key: tuple, build) -> WindowCompositor:
        """The base compositor re-planned along the chain axis by ``build(plan)``, built once per ``key``."""
        if key not in self._replanned:
            axis = self.base.chain_axis
            self._replanned[key] = self.base.with_plan(axis, build(self.base.plans[axis]))
        return self._replanned[key]

    def _moved(self, final: bool) -> WindowCompositor:
        """The overlapping grid moved by a new offset in [0, stride) at every evaluation; the run's last evaluation
        composes at sixteen-fold overlap (stride window / 16, at least 1, never coarser than the grid: with the
        default stride window / 4 that is four offsets at once, every offset of a window up to 16 wide). The clean
        output is that evaluation's estimate almost alone (an earlier step's error is mostly denoised away by the
        later ones), so one moved grid there would still imprint its borders on the output, at whatever phase it
        ended on; a fixed fraction of the window keeps the last evaluation's cost a fixed multiple of one grid's
        (about 4x) at any window size."""
        if final:
            return self._replan(
                ("final",),
                lambda p: plan_windows(
                    p.length, p.window, max(1, min(p.stride, p.window // FINAL_OVERLAP)), circular=p.circular
                ),
            )
        shift = self._next_shift(self.base.plans[self.base.chain_axis].stride)
        return self._replan(
            ("moved", shift), lambda p: moved_overlap(p.length, p.window, p.stride, shift, circular=p.circular)
        )

    def __call__(
        self, predict, model_in, t, i: int, final: bool = False, held: Anchors | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``final``: this is the run's last evaluation (the last resampling iteration of the last step). ``held``:
        the anchors held at this level, whose windows are guided by reconstruction (the overlapping grid only)."""
        window_out = None
        if self.spot:
            shift = self._next_shift(self.base.plans[self.base.chain_axis].window)
            tiles = self._replan(
                ("spot", shift), lambda p: shifted_tiling(p.length, p.window, shift, circular=p.circular)
            )
            out = tiles.compose(predict, model_in, t)[0]
        else:
            grid = self._moved(final) if self.moving else self.base
            if held is None:
                out, window_out = grid.compose(predict, model_in, t)
            else:
                out, window_out = guided_compose(grid, predict, model_in, t, i, held, self.scheduler, self.config)
            if self.moving:
                window_out = None  # a prune scores on the fixed plan
        c = self.config
        weight = global_view_weight(i, self.scheduler.num_steps, c.global_view_weight, c.global_view_end)
        if weight > 0:
            out = apply_global_view(predict, out, model_in, i, self.scheduler, self.base, weight)
        return out, window_out


def _prune(predict, score_predict, x, out, window_out, model_in, i, t, scheduler, compositor, config, groups, pop):
    """One prune: rank (whole candidates or window splices), rebuild the population. Returns the new latents, model
    outputs, a `(G * B,)` bool mask of refilled copies (they take a diverging step), the record's scores and the
    survivors (source row of every new candidate; None for splices)."""
    b = config.population
    abar = scheduler.abar(i)
    need_windows = config.selection == "window" or config.prune_score == "disagreement"
    if need_windows and window_out is None:  # spot or moved grid: score on the fixed overlapping plan (prune)
        window_out = compositor.compose(predict, model_in, t, phase="prune")[1]
    costs = None
    if need_windows:
        window_x0 = scheduler.predict_x0(window_out, compositor.split(model_in), abar)
        window_x0 = pop.gather(window_x0, per=compositor.num_windows, what="gathering the window estimates")
        axis = compositor.chain_axis
        costs = overlap_costs(window_x0, compositor.plans[axis], axis - 1, groups, b)
    unary = None
    if config.prune_score == "curvature":
        x0 = scheduler.predict_x0(out, model_in, abar)
        g = score_candidates(score_predict, x0, scheduler, compositor, config, per_window=True)  # (G*B, M)
        unary = pop.gather(g).reshape(groups, b, -1)
    k = config.num_elites if config.selection == "candidate" or config.num_elites < b else b
    counts = torch.tensor(refill_counts(b, k), device=x.device)
    copies = refill_copies(b, k, groups, x.device)
    if config.selection == "candidate":
        if unary is not None:
            scores = aggregate_scores(unary.reshape(groups * b, -1), config.score_aggregation).reshape(groups, b)
        else:
            scores = own_disagreement(costs)
        index = refill_index(distinct_elites(scores, pop.digests(x), k), b)
        scheduler.remap(lambda history: pop.take(history, index))
        return pop.take(x, index), pop.take(out, index), copies, scores, index.tolist()
    axis = compositor.chain_axis
    plan = compositor.plans[axis]
    m_chain = plan.num_windows
    if unary is None:
        unary = torch.zeros(groups, b, m_chain, dtype=torch.float64, device=x.device)
    else:  # curvature per chain window (summed over the other axes), on the disagreement's scale
        unary = unary.reshape(groups, b, -1, m_chain).sum(2).double()
        diag = costs.diagonal(dim1=-2, dim2=-1)
        unary = unary * (diag.mean() / unary.mean().clamp(min=1e-12))
    paths, total = splice_paths(unary, costs, circular=plan.circular)
    chosen = select_paths(paths, total, k)  # (G, K, M)
    refilled = chosen.repeat_interleave(counts, dim=1)  # (G, B, M)
    owner = owner_windows(plan)
    scheduler.reset_history()  # a spliced candidate has no single history
    # a splice takes windows from any candidate: the population is made whole on every process first
    new_x = splice(pop.gather(x, what="gathering the population"), refilled, owner, axis, b)
    new_out = splice(pop.gather(out, what="gathering the population"), refilled, owner, axis, b)
    return new_x, new_out, copies, torch.sort(total, dim=1).values, None


def parallel_steps(
    predict,
    x,
    first,
    scheduler,
    compositor,
    config,
    generator,
    anchors,
    hooks,
    pop,
    bar,
    history,
    step_offset=0,
    phase="sample",
) -> tuple[torch.Tensor, bool]:
    """Steps ``first .. T - 1`` of the parallel composition on the whole population ``x`` (at level ``first``);
    returns the latents at the clean end (anchors held) and whether the caller's ``interrupt`` stopped it. The
    harmonisation pass of the sequential composition runs the same steps from a late level (``step_offset``: where its
    steps stand in the run's progress and history)."""
    step_callback, guidance, interrupt = hooks.step_callback, hooks.guidance, hooks.interrupt
    groups = x.shape[0] // config.population
    n = scheduler.num_steps
    compose = _Composer(compositor, scheduler, config)
    # the harmonisation pass guides the windows that hold a user's anchor (its only held positions), as the search
    # did under held_positions="anchored" / "reconstruction"; the parallel methods replace (their baselines' way)
    guide = anchors is not None and phase == "harmonise" and config.held_positions != "replace"
    interrupted = False
    for i in range(first, n):
        pop.at("step", step_offset + i)
        if pop.interrupted(interrupt):
            interrupted = True
            break
        t = scheduler.timesteps[i]
        if guidance is not None:
            x = guidance(i, t, x)
        resample = config.resample_at(i, n)
        for u in range(resample):
            model_in = scheduler.model_input(x, i)
            held = Anchors(anchors.held_at(i, first, n), anchors.values) if guide else None
            out, window_out = compose(predict, model_in, t, i, final=i == n - 1 and u == resample - 1, held=held)
            if u < resample - 1:
                x_next = scheduler.step(out, i, x, generator, eta=config.eta)
                if anchors is not None:
                    x_next = anchors.inpaint(x_next, i + 1, scheduler, generator, first)
                x = scheduler.renoise(x_next, i, generator)
                scheduler.reset_history()
        if hooks.estimate_callback is not None:
            hooks.estimate_callback(i, scheduler.predict_x0(out, model_in, scheduler.abar(i)))
        record = StepRecord(step=step_offset + i, timestep=float(t), resample=resample, pruned=False)
        copies = None
        if config.prunes_at(i, n):
            pop.at("prune", i)
            x, out, copies, scores, survivors = _prune(
                predict,
                hooks.score_predict,
                x,
                out,
                window_out,
                model_in,
                i,
                t,
                scheduler,
                compositor,
                config,
                groups,
                pop,
            )
            record.pruned = True
            record.scores, record.survivors = scores.tolist(), survivors
            if hooks.prune_callback is not None:
                hooks.prune_callback(record)
        x_next = scheduler.step(out, i, x, generator, eta=config.eta)
        if copies is not None and copies.any():
            # refilled copies of one elite would stay bit-identical under a noise-free step: they take the
            # ancestral (eta = 1) step instead, which keeps the marginals and makes them diverge
            diverged = scheduler.ancestral_step(out, i, x, generator)
            shape = (-1,) + (1,) * (x.ndim - 1)
            x_next = torch.where(copies.reshape(shape), diverged, x_next)
        x = x_next
        if anchors is not None:
            x = anchors.inpaint(x, i + 1, scheduler, generator, first)
        if step_callback is not None:
            changed = step_callback(i, t, x)
            if changed is not None:
                x = changed
        if history is not None:
            history.append(record)
        bar.set_postfix(phase="prune" if record.pruned else phase, U=resample, refresh=False)
        bar.update()
    if anchors is not None and not interrupted:
        # the clean end holds the anchors themselves: a scheduler's last level may keep abar < 1 (DDIM without
        # set_alpha_to_one), and its matched noise would otherwise stay on the anchored positions
        x = anchors.hold(x)
    return x, interrupted


def parallel_generation(
    predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop
) -> SearchResult:
    """The parallel compositions from the first step to the final ranking (``pop``: this process's share, if any)."""
    groups = latents.shape[0] // config.population
    x = latents
    if anchors is not None:
        x = anchors.inpaint(x, 0, scheduler, generator)
    history: list[StepRecord] | None = [] if config.return_history else None
    with hooks.progress_bar(scheduler.num_steps) as bar:
        hooks.schedule_started(0)
        x, interrupted = parallel_steps(
            predict, x, 0, scheduler, compositor, config, generator, anchors, hooks, pop, bar, history
        )
    return finish(hooks.score_predict, x, scheduler, compositor, config, groups, history, pop, interrupted)
