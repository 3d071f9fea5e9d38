"""The sequential composition: the windows one after another, each continuing the finished ones held as anchors,
the population pruned after windows, then the harmonisation pass (the parallel composition from a level) and the
final ranking."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from diffusers.utils.torch_utils import randn_tensor

from .compositor import WindowCompositor, WindowRows
from .config import CDGSConfig
from .harmonization import _harmonize_and_finish
from .population import Anchors, SearchHooks, SearchResult, StepRecord, curvature, finish
from .pruning import (
    aggregate_scores,
    distinct_elites,
    refill_copies,
    refill_index,
)
from .reconstruction import guided_model_output
from .resampling import ResamplingScheduler
from .short_schedule import ShortSchedule, short_levels
from .windows import WindowPlan


@dataclass
class _Canvas:
    """The population as the sequence builds it: ``clean`` holds the positions finished so far (``finished``, the
    anchors included), ``noise`` the starting noise of the positions still to come, ``window_scores`` `(N, k)` each
    candidate's curvature of its finished windows, as far as they were scored (one column per scored window)."""

    noise: torch.Tensor
    clean: torch.Tensor
    finished: torch.BoolTensor
    window_scores: torch.Tensor
    anchored: torch.BoolTensor  # `(1, *S)` the user's anchors (not the finished windows)

    @property
    def cumulative(self) -> torch.Tensor:
        """`(N,)` each candidate's summed curvature over its scored windows (what the prunes rank by)."""
        return self.window_scores.sum(dim=1)

    @classmethod
    def start(cls, latents: torch.Tensor, anchors: Anchors | None) -> _Canvas:
        """Nothing finished but the anchors; every other position holds its starting noise (``latents``)."""
        finished = torch.zeros(1, *latents.shape[1:], dtype=torch.bool, device=latents.device)
        clean = torch.zeros_like(latents)
        if anchors is not None:
            finished = finished | anchors.mask.to(latents.device).expand_as(finished)
            clean = anchors.place(clean)
        scores = torch.zeros(latents.shape[0], 0, dtype=torch.float64, device=latents.device)
        return cls(latents, clean, finished, scores, finished.clone())

    def write(self, window: _Window, x: torch.Tensor) -> None:
        """Window ``window`` is finished with latents ``x`` (its held positions keep their values)."""
        self.clean = _write_window(self.clean, torch.where(window.held, window.held_values.to(x), x), window.where)
        self.finished = _write_window(self.finished, torch.ones_like(window.held[:1]), window.where)


@dataclass
class _Window:
    """Window ``m``, ``k``-th in the order: its rows, the index of its positions in the full latent, which of them
    are held (finished or anchored) and their values."""

    k: int
    m: int
    rows: WindowRows
    where: tuple
    held: torch.BoolTensor
    held_values: torch.Tensor
    holds_anchor: bool = False  # some of its positions are a user's anchor (``held_positions="anchored"`` guides it)
    # ``prune_score="disagreement"``: `(N,)` per model evaluation of the window, its Tweedie estimate's disagreement
    # with the held positions (:func:`held_disagreement`)
    disagreements: list = field(default_factory=list)

    @property
    def anchor(self) -> Anchors:
        return Anchors(mask=self.held, values=self.held_values)


def sequential_generation(
    predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop
) -> SearchResult:
    """The sequential baseline (``method="sequential"``): windows one after another (left to right, first frame to
    last), each denoised on its own while the positions earlier windows finished are held as anchors, inpainted with
    matched noise at every level and resampled U(t) times (RePaint), so each window continues its finished
    neighbour. Every window starts from the caller's noise at its positions. Costs M * sum_t U(t) window evaluations
    per candidate, i.e. MultiDiffusion's count at U = 1; B > 1 candidates are ranked at the end as usual.

    Without anchors the windows go left to right (first frame to last). With anchors they go outward from them
    (:func:`window_order`), so every window is generated next to something already fixed, and a window lying wholly
    inside the anchors is skipped (no model call). ``step_callback`` is called at every step of every generated
    window with the step's index and the canvas (see :func:`guided_search`); ``guidance`` at every step of every
    window, with that window's latents. After an ``interrupt`` the latents come back as the step callback last saw
    them (diffusers' meaning): the canvas as it stands (finished positions clean, the window at its level, the rest
    their starting noise), or the harmonisation pass's latents at its step; unranked.
    """
    b, n, m_total = config.population, scheduler.num_steps, compositor.num_windows
    groups = latents.shape[0] // b
    rows_all = compositor.rows(latents.shape[0], latents.device)
    canvas = _Canvas.start(latents, anchors)
    prunes = config.method == "cdgs" and config.num_elites < b
    # the final ranking reads the windows' scores as they were measured (a finished window never changes)
    ranked_by_prunes = config.rank_by == "prunes" and config.scores_final()
    history: list[StepRecord] | None = [] if config.return_history else None
    harmonize_at = config.harmonize_level(n)
    search = search_schedule(scheduler, config)
    steps = search.num_steps
    with hooks.progress_bar(m_total * steps + (n - harmonize_at if harmonize_at is not None else 0)) as bar:
        for k, m in enumerate(window_order(compositor, canvas.finished)):
            shift = bridge_shift(compositor, canvas.finished, m)
            window = _window(compositor, canvas, rows_all, k, m, latents, shift)
            if bool(window.held.all()):  # inside the anchors: nothing to generate, no model call
                bar.update(steps)
                continue
            bar.set_postfix(window=f"{k + 1}/{m_total}", phase="sample", refresh=False)
            x, interrupted = _denoise_window(
                predict, window, canvas, search, compositor, config, generator, hooks, pop, bar, history
            )
            if interrupted:  # the canvas as the step callback last saw it, unranked
                shown = _canvas_view(canvas, window, x)
                return finish(hooks.score_predict, shown, scheduler, compositor, config, groups, history, pop, True)
            canvas.write(window, x)
            last = k == m_total - 1
            prunes_here = prunes and not last and k % config.prune_every == 0
            if prunes_here or ranked_by_prunes:
                bar.set_postfix(window=f"{k + 1}/{m_total}", phase="prune" if prunes_here else "score", refresh=True)
                _score_window(canvas, window, scheduler, compositor, config, hooks, pop, "final" if last else "prune")
            if prunes_here:
                _sequential_prune(canvas, window, search, config, generator, hooks, pop, history)
            if hooks.estimate_callback is not None:
                hooks.estimate_callback(k + 1, canvas.clean)
        ranking = aggregate_scores(canvas.window_scores, config.score_aggregation) if ranked_by_prunes else None
        if harmonize_at is None:
            bar.set_postfix(window=f"{m_total}/{m_total}", phase="rank", refresh=True)
            score = hooks.score_predict
            return finish(score, canvas.clean, scheduler, compositor, config, groups, history, pop, scores=ranking)
        tail = (scheduler, compositor, config, generator, anchors, hooks, pop, bar, history)
        return _harmonize_and_finish(predict, canvas.clean, harmonize_at, *tail, ranking=ranking)


def search_schedule(scheduler: ResamplingScheduler, config: CDGSConfig):
    """The schedule the sequential search runs its windows on: ``scheduler`` itself, or the short schedule of
    ``config.search_levels`` of its levels (:class:`~cdgs_gen.short_schedule.ShortSchedule`)."""
    n = scheduler.num_steps
    levels = config.search_levels(n)
    return scheduler if levels >= n else ShortSchedule(scheduler, short_levels(n, levels))


def _window(compositor, canvas: _Canvas, rows_all: WindowRows, k: int, m: int, latents, shift: int = 0) -> _Window:
    """Window ``m`` of every candidate (moved by ``shift`` positions along the chain axis: :func:`bridge_shift`),
    with the positions the canvas holds there."""
    batch = latents.shape[0]
    rows = rows_all.select(torch.arange(batch, device=latents.device) * compositor.num_windows + m)
    where = _window_index(compositor, m, latents.device, shift)
    held = canvas.finished[where].expand(batch, *compositor.window_shape(latents.shape))
    return _Window(k, m, rows, where, held, canvas.clean[where], bool(canvas.anchored[where].any()))


def _denoise_window(
    predict, window: _Window, canvas: _Canvas, scheduler, compositor, config, generator, hooks, pop, bar, history
) -> tuple[torch.Tensor, bool]:
    """All steps of one window from its starting noise, its held positions inpainted at every level (RePaint):
    the window's clean latents, or its latents at the step ``interrupt`` stopped it; and whether it did."""
    n = scheduler.num_steps
    # hooks and the history see the sampling schedule's own step index (a short schedule's step ``i`` is level
    # ``scheduler.level(i)`` of the full one): window k's steps are k * T + level
    level, full_n = scheduler.level, scheduler.full.num_steps
    x = window.anchor.inpaint(canvas.noise[window.where], 0, scheduler, generator)
    scheduler.reset_history()
    hooks.schedule_started(0)
    for i in range(n):
        pop.at("step", window.k * full_n + level(i))
        if pop.interrupted(hooks.interrupt):
            return x, True
        t = scheduler.timesteps[i]
        if hooks.guidance is not None:  # per-step hooks (dynamic CFG) see the window being denoised
            x = hooks.guidance(level(i), t, x)
        resample = config.resample_at(i, n)
        x = _window_step(predict, x, i, t, resample, window, scheduler, compositor, config, generator)
        if hooks.step_callback is not None:
            x = _show_covered_levels(hooks, scheduler, i, x, window, canvas)
        if history is not None:
            record = StepRecord(step=window.k * full_n + level(i), timestep=float(t), resample=resample, pruned=False)
            history.append(record)
        bar.update()
    # an interrupt at the window's last step: the canvas with this window as the callback saw it, not the next one's
    return x, pop.interrupted(hooks.interrupt)


def held_disagreement(x0: torch.Tensor, window: _Window) -> torch.Tensor:
    """`(N,)` how much each row's Tweedie estimate ``x0`` of the window disagrees with the finished positions it holds:
    the mean squared difference over the held positions (0 for a window that holds none)."""
    held = window.held.to(torch.float64)
    error = (x0.to(torch.float64) - window.held_values.to(x0.device, torch.float64)) ** 2 * held
    return error.flatten(1).sum(1) / held.flatten(1).sum(1).clamp(min=1.0)


def _window_step(predict, x, i, t, resample, window: _Window, scheduler, compositor, config, generator):
    """Step ``i`` of one window: U(t) = ``resample`` evaluations, each followed by the step and the held positions
    inpainted at the next level, and (but the last) a jump back to level ``i`` by the exact forward kernel; the
    evaluations guided by reconstruction where ``held_positions`` asks for it in this window. With
    ``prune_score="disagreement"`` each evaluation below the noisiest level records the window's disagreement with
    its held positions (at the noisiest level they are noise to the model too)."""
    anchor = window.anchor
    guided = config.held_positions == "reconstruction" or (config.held_positions == "anchored" and window.holds_anchor)
    for u in range(resample):
        model_in = scheduler.model_input(x, i)
        if guided:
            weight, gradient = config.reconstruction_weight, config.reconstruction_gradient
            out = guided_model_output(
                predict, model_in, i, t, window.rows, anchor, scheduler, compositor, weight, gradient,
                config.reconstruction_schedule,
            )  # fmt: skip
        else:
            out = compositor.evaluate(predict, model_in, t, window.rows)
        if config.prune_score == "disagreement" and i > 0:
            x0 = scheduler.predict_x0(out, model_in, scheduler.abar(i))
            window.disagreements.append(held_disagreement(x0, window))
        x_next = anchor.inpaint(scheduler.step(out, i, x, generator, eta=config.eta), i + 1, scheduler, generator)
        if u < resample - 1:
            x = scheduler.renoise(x_next, i, generator)
            scheduler.reset_history()
    return x_next


def _show_covered_levels(hooks: SearchHooks, scheduler, i: int, x, window: _Window, canvas: _Canvas) -> torch.Tensor:
    """The step callback after step ``i``, once for every level of the sampling schedule the step covers (a short
    schedule's step jumps over several), with that level's index and timestep and the latents after the step: a
    callback keyed on the step index (diffusers' CFG cutoffs, a per-step counter) sees every step as on the parent.
    A callback that sets the interrupt stops the calls there."""
    full = scheduler.full
    for level in range(scheduler.level(i), scheduler.level(i + 1)):
        x = _show_canvas(hooks.step_callback, level, full.timesteps[level], x, window, canvas)
        if hooks.interrupt is not None and bool(hooks.interrupt()):
            break
    return x


def _canvas_view(canvas: _Canvas, window: _Window, x: torch.Tensor) -> torch.Tensor:
    """The whole population as it stands: finished positions clean, the window ``x`` at its level, the rest their
    starting noise."""
    return _write_window(
        torch.where(canvas.finished, canvas.clean, canvas.noise), torch.where(window.held, window.held_values, x),
        window.where,
    )  # fmt: skip


def _show_canvas(step_callback, i, t, x, window: _Window, canvas: _Canvas) -> torch.Tensor:
    """The step callback sees the whole population (:func:`_canvas_view`); what it returns is read back the same
    way. Returns the window's latents."""
    shown = _canvas_view(canvas, window, x)
    changed = step_callback(i, t, shown)
    if changed is None:
        return x
    in_window = _write_window(torch.zeros_like(canvas.finished), torch.ones_like(window.held[:1]), window.where)
    canvas.clean = torch.where(canvas.finished, changed, canvas.clean)
    window.held_values = torch.where(window.held, changed[window.where], window.held_values)
    canvas.noise = torch.where(canvas.finished | in_window, canvas.noise, changed)
    return torch.where(window.held, x, changed[window.where])


def _score_window(canvas: _Canvas, window: _Window, scheduler, compositor, config, hooks, pop, phase: str) -> None:
    """The score of every candidate's newest finished window, appended to the candidates' window scores: its
    curvature (Eq. 4, over the prunes' inversion levels of the sampling schedule; counted as ``phase``), or with
    ``prune_score="disagreement"`` its summed disagreement with the positions it held, read from its own model
    evaluations (no model call)."""
    pop.at(phase, window.k * scheduler.num_steps + scheduler.num_steps - 1)
    if config.prune_score == "disagreement":
        zero = torch.zeros(window.held.shape[0], dtype=torch.float64, device=canvas.clean.device)
        g = torch.stack(window.disagreements).sum(0) if window.disagreements else zero
    else:
        windows = canvas.clean[window.where]
        g = curvature(
            hooks.score_predict, windows, window.rows, scheduler, compositor, config, "prune", count_as=phase
        )
    canvas.window_scores = torch.cat([canvas.window_scores, pop.gather(g).double()[:, None]], dim=1)


def _sequential_prune(canvas: _Canvas, window: _Window, scheduler, config, generator, hooks, pop, history):
    """Guided search over the sequence: rank by the summed curvature of the finished windows, keep the K best and
    refill; the copies draw fresh noise for the positions still to come, so they diverge."""
    b, n = config.population, scheduler.num_steps
    full = scheduler.full  # the history counts the sampling schedule's levels
    latents = canvas.noise
    groups = latents.shape[0] // b
    scores = canvas.cumulative.reshape(groups, b)
    index = refill_index(distinct_elites(scores, pop.digests(canvas.clean), config.num_elites), b)
    copies = refill_copies(b, config.num_elites, groups, latents.device)
    copies = copies.reshape(-1, *([1] * (latents.ndim - 1)))
    fresh = randn_tensor(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
    canvas.clean, canvas.window_scores = pop.take(canvas.clean, index), canvas.window_scores[index]
    canvas.noise = torch.where(copies, fresh * scheduler.init_noise_scale, pop.take(canvas.noise, index))
    record = StepRecord(
        step=window.k * full.num_steps + full.num_steps - 1,
        timestep=float(full.timesteps[-1]),
        resample=config.resample_at(n - 1, n),
        pruned=True,
        scores=scores.tolist(),
        survivors=index.tolist(),
    )
    if history is not None:
        history[-1] = record
    if hooks.prune_callback is not None:
        hooks.prune_callback(record)


def window_order(compositor: WindowCompositor, fixed: torch.Tensor) -> list[int]:
    """The order in which the sequential loop generates the windows: outward from the fixed (anchored) positions
    along the chained axis, nearest first (around the circle for a 360-degree plan), then the windows holding more
    of them, then left to right. With nothing fixed, or only a run at the left edge, that is left to right.

    With two anchored runs or more (two photos, a clip and keyframes), grown from each: every photo is continued by
    content made next to it, and the pieces meet in the generated part, by a window that holds both
    (:func:`bridge_shift`); a piece grown from the first photo alone reaches the next one with the first one's
    content and meets it at its border. Unless the plan cannot bridge where the pieces meet (windows of 2 at stride
    1: a window holding both sides has no position left to make), so that two neighbouring positions would be made
    by no window together (:func:`_unmade_links`), and growing from the first run leaves no more of them: then from
    the first run only, the second met by the window that reaches it (as before stop 48). The windows holding more
    fixed positions come first among the nearest: on a video plan (4 frames at stride 2) the window holding three
    keyframes before the one holding one leaves a gap that one moved window bridges. A grid of windows (a tall
    panorama) grows from the first run.
    ``fixed``: a bool tensor broadcastable to one latent `(1, *S)`."""
    m_total = compositor.num_windows
    plan = compositor.plans[compositor.chain_axis]
    column = _fixed_columns(compositor, fixed, whole=False)
    anchored = torch.nonzero(column).flatten()
    if anchored.numel() == 0:
        return list(range(m_total))
    first_run = _first_run(anchored)
    first = _outward(plan, column, m_total, first_run)
    if first_run.numel() == anchored.numel() or len(compositor.plans) != 1:
        return first
    every = _outward(plan, column, m_total, anchored)
    whole = _fixed_columns(compositor, fixed, whole=True)
    unmade = _unmade_links(plan, whole, every)
    return every if unmade == 0 or unmade < _unmade_links(plan, whole, first) else first


def _first_run(anchored: torch.Tensor) -> torch.Tensor:
    """The first run of consecutive positions in the sorted positions ``anchored``."""
    gaps = torch.nonzero(anchored.diff() > 1).flatten()
    return anchored[: int(gaps[0]) + 1] if gaps.numel() else anchored


def _fixed_columns(compositor: WindowCompositor, fixed: torch.Tensor, whole: bool) -> torch.Tensor:
    """`(L,)` bool on the CPU: the chain-axis positions that are fixed in every entry (``whole``) or in any."""
    axis = compositor.chain_axis
    dims = [d for d in range(fixed.ndim) if d != axis]
    if not dims:
        return fixed.reshape(-1).cpu()
    return (fixed.all(dim=dims) if whole else fixed.any(dim=dims)).reshape(-1).cpu()


def _outward(plan: WindowPlan, column: torch.Tensor, m_total: int, start: torch.Tensor) -> list[int]:
    """The windows sorted by their distance to the positions ``start``, then by fixed positions held (more first),
    then left to right (``m`` runs over the chain plan fastest)."""
    key = {}
    for m in range(m_total):
        positions = plan.index[m % plan.num_windows].cpu()
        gap = (positions[:, None] - start[None, :]).abs()
        if plan.circular:
            gap = torch.minimum(gap, plan.length - gap)
        key[m] = (int(gap.min()), -int(column[positions].sum()), m)
    return sorted(range(m_total), key=key.__getitem__)


def _unmade_links(plan: WindowPlan, column: torch.Tensor, order: list[int]) -> int:
    """How many neighbouring positions (i, i + 1) no window makes together -- none holds both while one of them
    is still free -- when the windows run in ``order``, moved as :func:`bridge_shift` moves them. Two anchored
    neighbours are the user's and do not count. ``column``: `(L,)` bool, the positions fixed at the start."""
    fixed, made = column.clone(), column[:-1] & column[1:]
    if plan.circular:
        made = torch.cat([made, (column[-1] & column[0]).reshape(1)])
    for m in order:
        positions = _moved(plan, m, _shift(plan, fixed, m)).cpu()
        held = fixed[positions]
        if bool(held.all()):
            continue
        links = positions[:-1][~(held[:-1] & held[1:])]  # link i joins i and i + 1 (mod L around a circle)
        made[links] = True
        fixed[positions] = True
    return int((~made).sum())


def bridge_shift(compositor: WindowCompositor, fixed: torch.Tensor, m: int) -> int:
    """How far window ``m`` moves along the chain axis to bridge to fixed positions beyond its edge: 0 or +-s.

    Why: a window whose free positions run up to its edge, where the next position is already fixed (where two
    pieces grown from two photos meet; the far side of a 360-degree plan's wrap), would finish them without seeing
    what they meet, and the two would meet with a step no window saw. Moved by s = half its fixed positions (at most
    the fixed run beyond its edge), it holds both sides -- the positions it continues and the ones it meets -- and
    inpaints between them as every window does (guided by reconstruction only where it holds a user's anchor: a
    guided bridge measured no better on the worlds and costs one more evaluation per row, docs/seams.md, "Stop
    48"). Its model rows stay window ``m``'s. Only with one windowed axis (a row of windows; a grid of them is
    left as it is), on whole fixed columns / frames; ``fixed``: `(1, *S)` bool."""
    if len(compositor.plans) != 1:
        return 0
    return _shift(compositor.plans[compositor.chain_axis], _fixed_columns(compositor, fixed, whole=True), m)


def _shift(plan: WindowPlan, column: torch.Tensor, m: int) -> int:
    """:func:`bridge_shift` on the fixed positions ``column`` `(L,)` of one plan."""
    positions = plan.index[m].cpu()
    held = column[positions]
    if bool(held.all()) or not bool(held.any()):
        return 0
    for direction, edge_free, ahead in ((1, ~held[-1], held), (-1, ~held[0], held.flip(0))):
        if not bool(edge_free):
            continue
        steps = torch.arange(1, plan.window + 1)
        beyond = positions[-1] + steps if direction == 1 else positions[0] - steps
        if plan.circular:
            beyond = beyond % plan.length
        else:
            beyond = beyond[(beyond >= 0) & (beyond < plan.length)]
        run_beyond = int(torch.cumprod(column[beyond].long(), 0).sum()) if beyond.numel() else 0
        run_near = int(torch.cumprod(ahead.long(), 0).sum())  # the fixed positions it continues, from its far edge
        if run_beyond and run_near + int((~held).sum()) == plan.window:  # fixed, then free to the edge: one piece each
            return direction * min(run_near // 2, run_beyond)
    return 0


def _moved(plan: WindowPlan, m: int, shift: int) -> torch.Tensor:
    """Window ``m``'s positions moved by ``shift`` along the plan (around the circle when it is circular)."""
    positions = plan.index[m]
    if shift:
        positions = (positions + shift) % plan.length if plan.circular else positions + shift
    return positions


def _window_index(compositor: WindowCompositor, m: int, device, shift: int = 0) -> tuple:
    """An index tuple that picks window ``m``'s positions out of a full latent `(B, *S)`, giving `(B, *window)` (the
    windowed axes stay in place: there is one of them, or they are adjacent, as a panorama's H and W); ``shift``
    moves it along the chain axis (:func:`bridge_shift`)."""
    counts = [p.num_windows for p in compositor.plans.values()]
    per_axis = []
    for c in reversed(counts):  # the window index is row-major over the plans, the last plan fastest
        per_axis.append(m % c)
        m //= c
    per_axis.reverse()
    last = max(compositor.plans)
    index: list = [slice(None)] * (last + 1)
    for k, (dim, plan) in enumerate(compositor.plans.items()):
        shape = [1] * len(counts)
        shape[k] = plan.window
        positions = _moved(plan, per_axis[k], shift if dim == compositor.chain_axis else 0)
        index[dim] = positions.to(device).reshape(shape)
    return tuple(index)


def _write_window(full: torch.Tensor, window: torch.Tensor, index: tuple) -> torch.Tensor:
    """Writes window values `(B, *window)` into a copy of ``full`` `(B, *S)` at ``index``."""
    out = full.clone()
    out[index] = window.to(out.dtype)
    return out
