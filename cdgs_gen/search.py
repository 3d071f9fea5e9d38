"""The guided-search denoising loop (paper Algorithms 1 and 2) and its one config.

``method`` switches parts of the same loop on:

* ``"multidiffusion"`` -- composition only (MultiDiffusion / GSC / Gen-L-Video): average window outputs, one
  scheduler step on the full latent. With ``num_candidates > 1`` it is best-of-N by the final score.
* ``"resample"`` -- composition + iterative resampling U(t) times per step ("CDGS w/o PR").
* ``"cdgs"`` -- composition + resampling + inversion-curvature pruning of the population between
  ``exploration_end`` and ``pruning_end`` (fractions of the schedule's progress).

One step ``i`` (level ``t_i``), for the whole population at once (Algorithm 2, then Algorithm 1 lines 4-9)::

    for u in 1..U(i):
        out = composed model output at x_i                       (Eq. 3, averaged over windows)
        if u < U(i):
            x_{i+1} = step(out, x_i); inpaint anchors at level i+1; x_i ~ q(x_i | x_{i+1})
    if pruning now: x0 = Tweedie(out, x_i); rank by curvature J(x0); keep the best K; refill to B
    x_{i+1} = step(out, x_i); inpaint anchors at level i+1

Randomness comes only from the caller's generator(s), drawn at full-latent shape, so the same seed gives the same
result bit for bit on CPU.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import torch
from tqdm.auto import tqdm

from .compositor import EvaluationStats, WindowCompositor, WindowPredictor
from .pruning import SCORE_AGGREGATIONS, aggregate_scores, inversion_curvature, refill_index, select_elites
from .resampling import RESAMPLE_SCHEDULES, Generator, ResampleSchedule, ResamplingScheduler, resample_count

METHODS = ("multidiffusion", "resample", "cdgs")
FINAL_SCORING = ("auto", "always", "never")


@dataclass
class CDGSConfig:
    """Everything that shapes the search; defaults are the paper's panorama settings (appendix table).

    Attributes:
        method: ``"multidiffusion"``, ``"resample"`` or ``"cdgs"``.
        num_candidates: population size B per prompt.
        elite_fraction: K = max(1, round(elite_fraction * B)) elites survive each pruning step; in (0, 1].
        max_resample: U_T, the most resampling iterations per step (``resample`` and ``cdgs``).
        resample_schedule: ``"paper"`` (U grows as ceil((T-t+1)/T * U_T)), ``"constant"`` or
            ``callable(step_index, num_steps) -> int``.
        exploration_end: k_e, progress fraction in [0, 1] where pruning starts.
        pruning_end: k_p, progress fraction in [k_e, 1] where pruning stops (1.0 prunes through the last step).
        inversion_fraction: P = max(2, round(inversion_fraction * T)) DDIM inversion steps for the curvature score.
        inversion_steps: P as a count; overrides ``inversion_fraction`` when set.
        score_aggregation: ``"sum"`` (paper), ``"mean"`` or ``"max"`` over a candidate's windows.
        final_scoring: score the finished population and return the best first: ``"auto"`` when B exceeds
            ``num_outputs``, ``"always"`` (also gives scores for a single candidate) or ``"never"``.
        num_outputs: how many candidates per prompt to return (best first); at most B.
        eta: DDIM-family stochasticity of the sampling step.
        return_history: keep per-step records (resample counts, candidate scores, survivors).
    """

    method: str = "cdgs"
    num_candidates: int = 10
    elite_fraction: float = 0.4
    max_resample: int = 10
    resample_schedule: ResampleSchedule = "paper"
    exploration_end: float = 0.2
    pruning_end: float = 0.5
    inversion_fraction: float = 0.5
    inversion_steps: int | None = None
    score_aggregation: str = "sum"
    final_scoring: str = "auto"
    num_outputs: int = 1
    eta: float = 0.0
    return_history: bool = False

    @classmethod
    def panorama(cls, **overrides) -> CDGSConfig:
        """The paper's panorama settings: B=10, U_T=10, k_e=0.2, k_p=0.5, K=0.4B, P=T/2 (T=50 on the scheduler)."""
        return cls(**overrides).validated()

    @classmethod
    def video(cls, **overrides) -> CDGSConfig:
        """The paper's video settings: T=30 (set on the scheduler), B=10, U_T=10, k_e=0.3, k_p=0.6, K=0.4B, P=T/2."""
        base = {"exploration_end": 0.3, "pruning_end": 0.6}
        return cls(**{**base, **overrides}).validated()

    def replace(self, **changes) -> CDGSConfig:
        return replace(self, **changes).validated()

    def validated(self) -> CDGSConfig:
        """Checks every field; returns self. Raises ValueError naming the field, its value and what is allowed."""

        def positive_int(name, value):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"`{name}` must be a positive int, got {value!r}.")

        def fraction(name, value, low_open=False):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            ok = ok and (0 < value <= 1 if low_open else 0 <= value <= 1)
            if not ok:
                allowed = "(0, 1]" if low_open else "[0, 1]"
                raise ValueError(f"`{name}` must be a number in {allowed}, got {value!r}.")

        if self.method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}, got {self.method!r}.")
        positive_int("num_candidates", self.num_candidates)
        positive_int("max_resample", self.max_resample)
        positive_int("num_outputs", self.num_outputs)
        fraction("elite_fraction", self.elite_fraction, low_open=True)
        fraction("exploration_end", self.exploration_end)
        fraction("pruning_end", self.pruning_end)
        fraction("inversion_fraction", self.inversion_fraction, low_open=True)
        if self.pruning_end < self.exploration_end:
            raise ValueError(
                f"`pruning_end` ({self.pruning_end}) must not be before `exploration_end` ({self.exploration_end})."
            )
        if self.inversion_steps is not None and (
            not isinstance(self.inversion_steps, int)
            or isinstance(self.inversion_steps, bool)
            or self.inversion_steps < 2
        ):
            raise ValueError(f"`inversion_steps` must be None or an int >= 2, got {self.inversion_steps!r}.")
        if not (callable(self.resample_schedule) or self.resample_schedule in RESAMPLE_SCHEDULES):
            raise ValueError(
                f"`resample_schedule` must be one of {RESAMPLE_SCHEDULES} or a callable, "
                f"got {self.resample_schedule!r}."
            )
        if self.score_aggregation not in SCORE_AGGREGATIONS:
            raise ValueError(
                f"`score_aggregation` must be one of {SCORE_AGGREGATIONS}, got {self.score_aggregation!r}."
            )
        if self.final_scoring not in FINAL_SCORING:
            raise ValueError(f"`final_scoring` must be one of {FINAL_SCORING}, got {self.final_scoring!r}.")
        if self.num_outputs > self.num_candidates:
            raise ValueError(
                f"`num_outputs` ({self.num_outputs}) must be at most `num_candidates` ({self.num_candidates}): the "
                "outputs are the best of the population."
            )
        if not isinstance(self.eta, (int, float)) or self.eta < 0:
            raise ValueError(f"`eta` must be a float >= 0, got {self.eta!r}.")
        return self

    @property
    def num_elites(self) -> int:
        return max(1, round(self.elite_fraction * self.num_candidates))

    def num_inversion_steps(self, num_steps: int) -> int:
        p = self.inversion_steps if self.inversion_steps is not None else round(self.inversion_fraction * num_steps)
        return max(2, min(int(p), num_steps))

    def resample_at(self, step_index: int, num_steps: int) -> int:
        if self.method == "multidiffusion":
            return 1
        return resample_count(self.resample_schedule, step_index, num_steps, self.max_resample)

    def prunes_at(self, step_index: int, num_steps: int) -> bool:
        if self.method != "cdgs" or self.num_elites >= self.num_candidates:
            return False
        progress = step_index / num_steps
        return self.exploration_end <= progress < self.pruning_end

    def scores_final(self) -> bool:
        return self.final_scoring == "always" or (
            self.final_scoring == "auto" and self.num_candidates > self.num_outputs
        )

    def as_dict(self) -> dict:
        return {
            f.name: (getattr(self, f.name) if not callable(getattr(self, f.name)) else "custom") for f in fields(self)
        }


@dataclass
class Anchors:
    """Fixed clean values at some positions (e.g. the start and goal of a chain), inpainted at every level.

    Attributes:
        mask: bool tensor broadcastable to the latent, True where the value is fixed.
        values: clean values broadcastable to the latent (only read where ``mask`` is True).
    """

    mask: torch.Tensor
    values: torch.Tensor

    def inpaint(self, sample: torch.Tensor, level: int, scheduler: ResamplingScheduler, generator: Generator):
        """Replaces the anchored positions by the anchors forward-noised to ``level`` (matched noise)."""
        clean = self.values.to(sample).expand_as(sample)
        noisy = scheduler.add_noise(clean, level, generator)
        return torch.where(self.mask.to(sample.device), noisy, sample)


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


def _default_progress(total: int):
    return tqdm(total=total, desc="CDGS", leave=False)


def score_candidates(
    predict: WindowPredictor,
    clean: torch.Tensor,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    config: CDGSConfig,
    phase: str = "prune",
) -> torch.Tensor:
    """`(N, *S)` clean samples -> `(N,)` curvature scores (lower is better), every window inverted in batches."""
    n = scheduler.num_steps
    p = config.num_inversion_steps(n)
    levels = list(range(n - 1, n - 1 - p, -1))  # from the clean end towards noise, the sampler's own levels
    abars = [scheduler.abar(k) for k in levels]
    timesteps = [scheduler.timesteps[k] for k in levels]
    rows = compositor.rows(clean.shape[0], clean.device)

    def evaluate(windows, t, r):
        return compositor.evaluate(predict, windows, t, r, phase=phase)

    g = inversion_curvature(evaluate, compositor.split(clean), rows, abars, timesteps, scheduler.prediction_type)
    return aggregate_scores(g.reshape(clean.shape[0], compositor.num_windows), config.score_aggregation)


def guided_search(
    predict: WindowPredictor,
    latents: torch.Tensor,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    config: CDGSConfig,
    generator: Generator = None,
    anchors: Anchors | None = None,
    step_callback: StepCallback | None = None,
    progress_bar: Callable[[int], contextlib.AbstractContextManager] | None = None,
    guidance: LatentGuidance | None = None,
) -> SearchResult:
    """Denoises a population of composed latents with resampling and pruning.

    Args:
        predict: the window denoiser ``predict(windows, t, rows) -> model_output`` (guidance already applied).
        latents: `(G * B, *S)` initial noise at level 0, in the scheduler's sample space (e.g. scaled by
            ``init_noise_sigma``); G prompt groups of B = ``config.num_candidates`` candidates each, group-major.
        scheduler: the wrapped sampling scheduler (timesteps set).
        compositor: window plan(s) over ``latents`` and the batching budget.
        config: the search settings (validated here).
        generator: one ``torch.Generator`` or one per row of ``latents``; the only source of randomness.
        anchors: positions held at fixed clean values, inpainted with matched noise at every level.
        step_callback: ``step_callback(i, t, latents)`` after each step; may return new latents.
        progress_bar: ``progress_bar(total)`` returning a tqdm-like context (default: tqdm).
        guidance: ``guidance(i, t, latents) -> latents`` applied at the start of every step, before the model is
            asked (e.g. SyncDiffusion's perceptual gradient step); None for none.

    Returns:
        A :class:`SearchResult` with the best ``num_outputs`` per group first.
    """
    config.validated()
    b = config.num_candidates
    if latents.shape[0] % b:
        raise ValueError(
            f"`latents` batch {latents.shape[0]} is not a multiple of num_candidates={b} (groups of B candidates)."
        )
    if isinstance(generator, list) and len(generator) not in (1, latents.shape[0]):
        raise ValueError(
            f"`generator` is a list of {len(generator)}; pass one generator or one per candidate row "
            f"({latents.shape[0]})."
        )
    groups = latents.shape[0] // b
    n = scheduler.num_steps
    x = latents
    if anchors is not None:
        x = anchors.inpaint(x, 0, scheduler, generator)
    history: list[StepRecord] | None = [] if config.return_history else None
    progress = progress_bar or _default_progress

    with progress(n) as bar:
        for i in range(n):
            t = scheduler.timesteps[i]
            if guidance is not None:
                x = guidance(i, t, x)
            resample = config.resample_at(i, n)
            for u in range(resample):
                model_in = scheduler.model_input(x, i)
                out = compositor(predict, model_in, t)
                if u < resample - 1:
                    x_next = scheduler.step(out, i, x, generator)
                    if anchors is not None:
                        x_next = anchors.inpaint(x_next, i + 1, scheduler, generator)
                    x = scheduler.renoise(x_next, i, generator)
                    scheduler.reset_history()
            record = StepRecord(step=i, timestep=float(t), resample=resample, pruned=False)
            if config.prunes_at(i, n):
                x0 = scheduler.predict_x0(out, model_in, scheduler.abar(i))
                scores = score_candidates(predict, x0, scheduler, compositor, config).reshape(groups, b)
                index = refill_index(select_elites(scores, config.num_elites), b)
                x, out = x[index], out[index]
                scheduler.reindex(index)
                record.pruned = True
                if history is not None:
                    record.scores, record.survivors = scores.tolist(), index.tolist()
            x = scheduler.step(out, i, x, generator)
            if anchors is not None:
                x = anchors.inpaint(x, i + 1, scheduler, generator)
            if step_callback is not None:
                changed = step_callback(i, t, x)
                if changed is not None:
                    x = changed
            if history is not None:
                history.append(record)
            bar.set_postfix(U=resample, prune="yes" if record.pruned else "no", refresh=False)
            bar.update()

    scores = None
    k = config.num_outputs
    order = torch.arange(k, device=x.device).expand(groups, k)
    if config.scores_final():
        all_scores = score_candidates(predict, x, scheduler, compositor, config, phase="final").reshape(groups, b)
        order = torch.sort(all_scores, dim=1, stable=True).indices[:, :k]
        scores = torch.gather(all_scores, 1, order)
    flat = (order + torch.arange(groups, device=x.device)[:, None] * b).reshape(-1)
    return SearchResult(
        latents=x[flat], scores=scores, population_index=order, history=history, stats=compositor.stats
    )
