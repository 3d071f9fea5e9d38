"""What both compositions of the search share: the result and record types, the hooks a caller gives, this
process's share of the population, the curvature scores and the final ranking."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from .anchors import Anchors  # noqa: F401  (re-exported: the search's names)
from .compositor import EvaluationStats, WindowCompositor, WindowPredictor
from .config import COMPOSITIONS, METHODS, CDGSConfig  # noqa: F401  (re-exported: the search's names)
from .parallel import SearchGroup
from .pruning import (
    aggregate_scores,
    distinct_elites,
    inversion_curvature,
    row_digest,
)
from .resampling import (
    ResamplingScheduler,
)


@dataclass
class StepRecord:
    """What one denoising step did: its resample count and, when it pruned, the scores and survivors."""

    step: int
    timestep: float
    resample: int
    pruned: bool
    scores: list[list[float]] | None = None
    survivors: list[int] | None = None


@dataclass
class SearchResult:
    """Output of :func:`guided_search`.

    Attributes:
        latents: `(G * num_outputs, *S)` final samples, per prompt group the best first.
        scores: `(G, num_outputs)` final curvature scores (lower is better), or None when not scored.
        population_index: `(G, num_outputs)` index of each returned candidate in its group's final population.
        history: per-step records when ``return_history`` was set, else None.
        stats: model evaluations (window rows and calls), total and by phase (sample, prune, final).
    """

    latents: torch.Tensor
    scores: torch.Tensor | None
    population_index: torch.LongTensor
    history: list[StepRecord] | None
    stats: EvaluationStats = field(default_factory=EvaluationStats)


StepCallback = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor | None]


LatentGuidance = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]


EstimateCallback = Callable[[int, torch.Tensor], None]


ScheduleStartCallback = Callable[[int], None]


def default_progress(total: int):
    return tqdm(total=total, desc="CDGS", leave=False)


def inversion_levels(scheduler: ResamplingScheduler, config: CDGSConfig, phase: str = "prune") -> list[int]:
    """The P sampling levels the inversion of a ``phase`` score visits (``"prune"`` or ``"final"``: see
    :meth:`CDGSConfig.inversion_stride`), from the clean end towards noise. A zero-SNR level (``abar = 0``,
    CogVideoX's first) has no finite DDIM inversion and is never included, so P is capped below it."""
    n = scheduler.num_steps
    stride = config.inversion_stride(n, phase)
    span = range(n - 1, max(-1, n - 1 - config.num_inversion_steps(n) * stride), -stride)
    levels = [k for k in span if scheduler.abar(k) > 0]
    if len(levels) < min(2, config.num_inversion_steps(n)):
        raise ValueError(
            f"the curvature score needs 2 inversion levels with noise level abar > 0; this schedule of {n} steps has "
            f"{len(levels)} among the last {config.num_inversion_steps(n)} at stride {stride}: use more "
            "`num_inference_steps`."
        )
    return levels


def curvature(predict, windows, rows, scheduler, compositor, config, phase: str, count_as: str | None = None):
    """`(N, *window)` clean windows with their rows -> `(N,)` inversion curvature (Eq. 4), all in batches, at the
    inversion levels of ``phase`` (``"final"``, or the prunes' for any other); the model calls are counted as
    ``count_as`` (default ``phase``)."""
    levels = inversion_levels(scheduler, config, "final" if phase == "final" else "prune")
    abars = [scheduler.abar(k) for k in levels]
    timesteps = [scheduler.timesteps[k] for k in levels]

    def evaluate(w, t, r):
        return compositor.evaluate(predict, w, t, r, phase=count_as or phase)

    return inversion_curvature(evaluate, windows, rows, abars, timesteps, scheduler.prediction_type)


def score_candidates(
    predict: WindowPredictor,
    clean: torch.Tensor,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    config: CDGSConfig,
    phase: str = "prune",
    per_window: bool = False,
) -> torch.Tensor:
    """`(N, *S)` clean samples -> `(N,)` curvature scores (lower is better; Eq. 4 summed over windows as
    ``config.score_aggregation`` says), every window inverted in batches; ``per_window=True`` gives the `(N, M)`
    curvature of every window instead."""
    rows = compositor.rows(clean.shape[0], clean.device)
    g = curvature(predict, compositor.split(clean), rows, scheduler, compositor, config, phase)
    g = g.reshape(clean.shape[0], compositor.num_windows)
    return g if per_window else aggregate_scores(g, config.score_aggregation)


class Population:
    """The search's operations across candidate rows, on one process or spread over a :class:`SearchGroup`: the
    same calls either way, so the loop has one code path (single process: plain indexing, no communication)."""

    def __init__(self, share: SearchGroup | None, num_rows: int):
        self.share = share
        self.num_rows = num_rows

    def at(self, phase: str, step: int) -> None:
        if self.share is not None:
            self.share.phase, self.share.step = phase, step

    def gather(self, values: torch.Tensor, per: int = 1, what: str = "gathering the scores") -> torch.Tensor:
        """Per-candidate values (``per`` rows each) made whole: each candidate's rows from the process that owns it."""
        if self.share is None:
            return values
        return self.share.gather_owned(values, self.num_rows, per=per, what=what)

    def digests(self, latents: torch.Tensor) -> torch.Tensor:
        """Per-candidate keys for the duplicate check of :func:`distinct_elites` (128-bit digests of the rows)."""
        return self.gather(row_digest(latents), what="gathering the candidates' digests")

    def take(self, values: torch.Tensor, index: torch.LongTensor) -> torch.Tensor:
        """``values[index]`` for the rows this process keeps (survivors move between processes as needed)."""
        return values[index] if self.share is None else self.share.take(values, index)

    def everywhere(self, values: torch.Tensor, index: torch.LongTensor) -> torch.Tensor:
        """``values[index]`` on every process (the winners)."""
        return values[index] if self.share is None else self.share.rows_everywhere(values, index)

    def interrupted(self, interrupt: Callable[[], bool] | None) -> bool:
        flag = interrupt is not None and bool(interrupt())
        if self.share is None or interrupt is None:
            return flag
        return self.share.any(flag)

    def total(self, stats: EvaluationStats) -> EvaluationStats:
        """The group's model work: every process's counts summed (one process: its own)."""
        if self.share is None:
            return stats
        parts = self.share.objects((stats.window_evals, stats.model_calls, stats.by_phase), "summing the counts")
        total = EvaluationStats()
        for rows, calls, by_phase in parts:
            total.window_evals += rows
            total.model_calls += calls
            for phase, count in by_phase.items():
                total.by_phase[phase] = total.by_phase.get(phase, 0) + count
        return total


def finish(
    predict, x, scheduler, compositor, config, groups, history, pop, interrupted=False, scores=None
) -> SearchResult:
    """Final ranking: the best ``num_outputs`` distinct candidates per group first (none after an interrupt).
    ``scores``: `(G * B,)` every candidate's score already measured (the sequential prunes'), whole on every
    process; None: the finished candidates are inverted (:func:`score_candidates`)."""
    b = config.population
    measured, scores = scores, None
    k = config.num_outputs
    order = torch.arange(k, device=x.device).expand(groups, k)
    pop.at("final", scheduler.num_steps)
    if config.scores_final() and not interrupted:
        if measured is None:
            measured = pop.gather(score_candidates(predict, x, scheduler, compositor, config, phase="final"))
        all_scores = measured.reshape(groups, b)
        order = distinct_elites(all_scores, pop.digests(x), k)
        scores = torch.gather(all_scores, 1, order)
    flat = (order + torch.arange(groups, device=x.device)[:, None] * b).reshape(-1)
    return SearchResult(
        latents=pop.everywhere(x, flat),
        scores=scores,
        population_index=order,
        history=history,
        stats=pop.total(compositor.stats),
    )


@dataclass(frozen=True)
class SearchHooks:
    """Everything a caller hooks into one search, in one object (``guided_search(..., hooks=SearchHooks(...))``);
    every hook is optional. A new hook is a field here and a call in the loops, nothing else.

    Attributes:
        step_callback: ``step_callback(i, t, latents)`` after every denoising step, as diffusers' loops call
            ``callback_on_step_end``: ``i`` is the step's index in the schedule (``0 .. T - 1``) and ``t`` its
            timestep; what it returns (not None) replaces ``latents``. ``latents`` is always the full population
            `(G * B, *S)`. The parallel compositions call it once per step. The sequential composition runs the
            schedule once per window, so it calls it at every step of every window (``i`` restarting at 0 for each
            window; on the default's short search schedule ``i`` is the sampling schedule's index of each level it
            visits, e.g. 0, 5, ..., 45 of 50; a window wholly inside the anchors is skipped, with no steps and no
            calls) and then at the
            harmonisation pass's steps (``i`` from its start level to ``T - 1``). There ``latents`` is the canvas as
            the sequence stands: finished positions clean, the window being denoised at level ``i + 1``, positions
            still to come as their starting noise; a returned tensor is read back the same way.
        progress_bar: ``progress_bar(total)`` returning a tqdm-like context (None: tqdm).
        guidance: ``guidance(i, t, latents) -> latents`` applied at the start of every step, before the model is
            asked (e.g. SyncDiffusion's perceptual gradient step).
        interrupt: ``interrupt() -> bool`` asked before every step (diffusers' ``pipe._interrupt``): once True, no
            further model call is made and the latents as they are come back, unranked (``scores`` None).
        estimate_callback: ``estimate_callback(i, x0)`` with the population's Tweedie estimate of the clean sample
            (paper Eq. 2, from the composed output already computed: no extra model call) after the model is asked
            at step ``i``; in the sequential composition, after each window, with the finished positions (``i`` =
            windows done). For previews of the search (``cdgs-gen app``).
        prune_callback: ``prune_callback(record)`` after each prune with its :class:`StepRecord` (every candidate's
            score, the survivors), while the search runs.
        schedule_start_callback: ``schedule_start_callback(i)`` each time a run of the schedule starts at step
            ``i``: once with 0 in the parallel compositions; in the sequential one before every window (0) and
            before the harmonisation pass (its start level).
        score_predict: set by :func:`~cdgs_gen.guided_search` from its ``score_predict`` argument (the denoiser the
            curvature scores ask); not a hook.
    """

    step_callback: StepCallback | None = None
    progress_bar: Callable[[int], contextlib.AbstractContextManager] | None = None
    guidance: LatentGuidance | None = None
    interrupt: Callable[[], bool] | None = None
    estimate_callback: EstimateCallback | None = None
    prune_callback: Callable[[StepRecord], None] | None = None
    schedule_start_callback: ScheduleStartCallback | None = None
    score_predict: WindowPredictor | None = None

    def schedule_started(self, first: int) -> None:
        if self.schedule_start_callback is not None:
            self.schedule_start_callback(first)
