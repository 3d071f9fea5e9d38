"""The guided-search denoising loop (paper Algorithms 1 and 2), the sequential composition, and their one config.

``method`` switches parts of the same loop on:

* ``"multidiffusion"`` -- composition only (MultiDiffusion / GSC / Gen-L-Video): average window outputs, one
  scheduler step on the full latent. With ``num_candidates > 1`` it is best-of-N by the final score.
* ``"spotdiffusion"`` -- multidiffusion on non-overlapping tiles whose grid shifts at every evaluation.
* ``"resample"`` -- composition + iterative resampling U(t) times per step ("CDGS w/o PR").
* ``"sequential"`` -- the windows one after another, each continuing the finished ones held as anchors.
* ``"cdgs"`` -- composition + resampling + pruning of the population. By default (chosen on the synthetic worlds)
  the composition is sequential and the population is pruned after every window; with ``composition="overlap"``
  or ``"spot"`` it is the paper's parallel search, pruning between ``exploration_end`` and ``pruning_end``
  (fractions of the schedule's progress), by whole candidates or by window splices.

One parallel step ``i`` (level ``t_i``), for the whole population at once (Algorithm 2, then Algorithm 1 lines
4-9)::

    for u in 1..U(i):
        out = composed model output at x_i                       (Eq. 3, averaged over windows; + global view)
        if u < U(i):
            x_{i+1} = step(out, x_i); inpaint anchors at level i+1; x_i ~ q(x_i | x_{i+1})
    if pruning now: x0 = Tweedie(out, x_i); rank by curvature J(x0) (Eq. 4) or overlap disagreement; keep the best
        K candidates or splices; refill to B (copies take an ancestral step so they diverge)
    x_{i+1} = step(out, x_i); inpaint anchors at level i+1

Randomness comes only from the caller's generator(s), drawn at full-latent shape, so the same seed gives the same
result bit for bit on CPU.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import torch
from diffusers.utils.torch_utils import randn_tensor
from tqdm.auto import tqdm

from .compositor import EvaluationStats, WindowCompositor, WindowPredictor
from .multiscale import apply_global_view, global_view_weight
from .parallel import SearchGroup
from .pruning import (
    SCORE_AGGREGATIONS,
    aggregate_scores,
    distinct_elites,
    inversion_curvature,
    overlap_costs,
    own_disagreement,
    refill_copies,
    refill_counts,
    refill_index,
    row_digest,
    select_paths,
    splice,
    splice_paths,
)
from .resampling import (
    RESAMPLE_SCHEDULES,
    Generator,
    ResampleSchedule,
    ResamplingScheduler,
    model_output_from_x0,
    resample_count,
)
from .windows import BLEND_MODES, owner_windows, plan_windows, shifted_tiling

METHODS = ("multidiffusion", "resample", "cdgs", "spotdiffusion", "sequential")
FINAL_SCORING = ("auto", "always", "never")
SELECTIONS = ("candidate", "window")
PRUNE_SCORES = ("curvature", "disagreement")
COMPOSITIONS = ("overlap", "spot", "sequential")
HELD_POSITIONS = ("replace", "reconstruction")
# Where the video default differs from the panorama default (the dataclass defaults).
_VIDEO_DEFAULTS: dict = {}
# Weyl sequence step for SpotDiffusion shifts: equidistributed over [0, 1) and reproducible without drawing randomness
# from the caller's generator (which would change every other method's noise stream).
_GOLDEN = 0.6180339887498949
# What the pipelines call ``num_outputs``, named in its errors so a pipeline user recognises the argument.
_OUTPUTS_ALIAS = "the pipelines' num_images_per_prompt / num_videos_per_prompt"


@dataclass
class CDGSConfig:
    """Everything that shapes the search, validated in one place.

    The defaults were chosen on the synthetic worlds (``python -m cdgs_gen.eval.benchmarks.length_bench``, README):
    ``cdgs`` generates the windows in sequence, each continuing the finished ones, with a population of B = 4, the
    K = 2 best kept after every window by the curvature of a 3-step inversion, and no resampling; then every candidate
    is harmonised from 0.8 of the schedule by the parallel composition (four-fold overlap, feathered weights, U = 2)
    and ranked -- coherent on every seed at 1x, 2x and 4x length on every world, exact and trained, and seamless on the
    smooth worlds, for about 7.6x multidiffusion's evaluations (``harmonize_from=1`` is the previous default, about
    4.5x, with a seam at every window boundary). :meth:`paper_panorama` and :meth:`paper_video` are the paper's
    settings (parallel composition, U_T = 10, P = T/2).

    Attributes:
        method: ``"cdgs"``, ``"multidiffusion"``, ``"resample"``, ``"spotdiffusion"`` (multidiffusion on shifted
            tiles) or ``"sequential"`` (windows in sequence, no pruning).
        num_candidates: population size B per prompt.
        elite_fraction: K = max(1, round(elite_fraction * B)) elites survive each pruning step; in (0, 1].
        max_resample: U_T, the most resampling iterations per step; None: 10 (the paper's) for ``resample`` and for
            ``cdgs`` on a parallel composition, else 1.
        resample_schedule: ``"paper"`` (U grows as ceil((T-t+1)/T * U_T)), ``"constant"`` or
            ``callable(step_index, num_steps) -> int``.
        exploration_end: k_e, progress fraction in [0, 1] where pruning starts.
        pruning_end: k_p, progress fraction in [k_e, 1] where pruning stops (1.0 prunes through the last step).
        inversion_fraction: P = max(2, round(inversion_fraction * T)) DDIM inversion steps for the curvature score.
        inversion_steps: P as a count (default 3: the least noisy steps, from the clean end); overrides
            ``inversion_fraction`` unless None.
        score_aggregation: ``"sum"`` (paper), ``"mean"`` or ``"max"`` over a candidate's windows.
        final_scoring: score the finished population and return the best first: ``"auto"`` when B exceeds
            ``num_outputs``, ``"always"`` (also gives scores for a single candidate) or ``"never"``.
        num_outputs: how many candidates per prompt to return (best first); at most B.
        eta: DDIM-family stochasticity of the sampling step (the one setting of it: the search loop hands it to
            every scheduler step); > 0 is refused on schedulers whose step has no eta term (e.g. CogVideoXDDIM).
        return_history: keep per-step records (resample counts, candidate scores, survivors).
        selection: how a prune builds the next population: ``"candidate"`` (the paper: the K best whole
            candidates) or ``"window"`` (splice: a dynamic programme along the chain of windows picks, per window, the
            candidate to take it from, paying each switch's overlap disagreement; the K cheapest distinct splices
            survive; see :func:`~cdgs_gen.pruning.splice_paths`).
        prune_score: what a prune ranks by: ``"curvature"`` (the paper's inversion curvature, P model calls per
            window) or ``"disagreement"`` (how much neighbouring windows' Tweedie estimates disagree on their overlaps:
            read from the step's own model outputs, no extra model call).
        prune_every: prune on every k-th step inside [exploration_end, pruning_end).
        composition: None (``"sequential"`` for ``cdgs``, ``"overlap"`` for the others), ``"overlap"`` (average
            overlapping windows, MultiDiffusion), ``"spot"`` (non-overlapping
            tiles on a grid shifted at every model evaluation, SpotDiffusion) or ``"sequential"`` (one window after
            another, each continuing the finished ones as anchors; with ``method="cdgs"`` the population is pruned
            after every ``prune_every``-th window by the summed curvature of its finished windows).
        global_view_end: progress fraction until which a downsampled global window (the whole latent pooled to one
            window, one extra model row per candidate and evaluation) sets the coarse band of the composed estimate;
            0 turns it off (see :mod:`cdgs_gen.multiscale`).
        global_view_weight: its weight at the first step, decaying to 0 at ``global_view_end``; in (0, 1].
        blend: overlap weights of the parallel composition and of the harmonisation pass: ``"uniform"`` (a flat
            average, 0.5 on a two-fold overlap: the paper's Bethe weights), ``"feathered"`` (a ramp across each
            window, so a position's estimate moves smoothly from one window to the next instead of changing at every
            window border, where a flat average leaves a seam on smooth content) or None: uniform for a parallel
            composition, feathered for the harmonisation pass.
        resample_between: None (resample at every step, as ``resample_schedule`` says) or ``(start, end)`` progress
            fractions: U(t) iterations only at steps whose progress lies in [start, end), one elsewhere (RePaint's
            jumps at chosen noise levels only).
        harmonize_from: sequential composition only: a progress fraction in [0, 1], 1 (no pass) or None (the
            method's default: 0.8 for ``cdgs``, no pass for the ``sequential`` baseline). When the sequence has fixed
            the layout, every candidate is forward-noised to that level (one exact draw) and finished by the parallel
            composition (then the final ranking chooses among the harmonised candidates), so every position is again
            the average of the windows covering it and the seams the sequence left where each window met the
            finished part are denoised away (an SDEdit of the composite). Costs (1 - harmonize_from) T x M' x
            ``harmonize_resample`` window evaluations per candidate (M' windows at ``harmonize_stride``); with
            ``harmonize_population=False`` per returned output.
        harmonize_resample: resampling iterations U at every step of the harmonisation pass (>= 1).
        harmonize_population: True (default): harmonise every candidate before the final ranking, which then sees
            the pass's outcome and drops a candidate whose pass flipped a decision (on the toy chain a pass over the
            outputs alone does, the ranked one does not); False: harmonise only the returned outputs, after the
            ranking (B / num_outputs times cheaper).
        held_positions: sequential composition: how a window continues the positions it holds (finished windows,
            anchors): ``"replace"`` (RePaint: they are replaced by the held values forward-noised, matched noise) or
            ``"reconstruction"`` (replaced, and the new positions' clean estimate follows the gradient of the held
            part's reconstruction error through the model's x0 estimate: Ho et al. 2022, "Video Diffusion Models",
            Sec. 3.1, x0_b - (w_r sqrt(abar) / 2) grad_{x_b} ||x_a - x0_a(x)||^2). Needs a model that autograd runs
            through; costs a backward pass per step (counted as two window evaluations per row, phase
            ``"guidance"``).
        reconstruction_weight: w_r of reconstruction guidance (> 0).
        harmonize_stride: the window stride of the harmonisation pass along the chained axis: a positive int at most
            the window, or None: a quarter of the window (at least 1), four-fold overlap. A finer stride than the
            plan's makes the gaps between positions alike: with two-fold overlap, a gap at a window border is inside
            one window, every other gap inside two.
    """

    method: str = "cdgs"
    num_candidates: int = 4
    elite_fraction: float = 0.4
    max_resample: int | None = None
    resample_schedule: ResampleSchedule = "paper"
    exploration_end: float = 0.2
    pruning_end: float = 0.5
    inversion_fraction: float = 0.5
    inversion_steps: int | None = 3
    score_aggregation: str = "sum"
    final_scoring: str = "auto"
    num_outputs: int = 1
    eta: float = 0.0
    return_history: bool = False
    selection: str = "candidate"
    prune_score: str = "curvature"
    prune_every: int = 1
    composition: str | None = None
    global_view_end: float = 0.0
    global_view_weight: float = 1.0
    blend: str | None = None
    resample_between: tuple[float, float] | None = None
    harmonize_from: float | None = None
    harmonize_resample: int = 2
    harmonize_stride: int | None = None
    harmonize_population: bool = True
    held_positions: str = "replace"
    reconstruction_weight: float = 1.0

    @classmethod
    def paper_panorama(cls, **overrides) -> CDGSConfig:
        """The paper's panorama settings (appendix table): B=10, U_T=10 (U grows with progress), k_e=0.2, k_p=0.5,
        K=0.4B, P=T/2 inversion steps (T=50 on the scheduler), whole-candidate selection by inversion curvature."""
        paper = dict(
            method="cdgs",
            num_candidates=10,
            elite_fraction=0.4,
            max_resample=10,
            resample_schedule="paper",
            exploration_end=0.2,
            pruning_end=0.5,
            inversion_fraction=0.5,
            inversion_steps=None,
            score_aggregation="sum",
            selection="candidate",
            prune_score="curvature",
            prune_every=1,
            composition="overlap",
            global_view_end=0.0,
        )
        return cls(**{**paper, **overrides}).validated()

    @classmethod
    def paper_video(cls, **overrides) -> CDGSConfig:
        """The paper's video settings: as :meth:`paper_panorama` with k_e=0.3, k_p=0.6 (T=30 on the scheduler)."""
        return cls.paper_panorama(**{"exploration_end": 0.3, "pruning_end": 0.6, **overrides})

    @classmethod
    def panorama(cls, **overrides) -> CDGSConfig:
        """This package's default panorama settings (the dataclass defaults; chosen on the synthetic worlds)."""
        return cls(**overrides).validated()

    @classmethod
    def video(cls, **overrides) -> CDGSConfig:
        """This package's default video settings (chosen on the synthetic worlds)."""
        return cls(**{**_VIDEO_DEFAULTS, **overrides}).validated()

    @classmethod
    def preset(cls, name: str, **overrides) -> CDGSConfig:
        """A named preset: ``"panorama"``, ``"video"``, ``"paper_panorama"`` or ``"paper_video"``."""
        presets = {
            "panorama": cls.panorama,
            "video": cls.video,
            "paper_panorama": cls.paper_panorama,
            "paper_video": cls.paper_video,
        }
        if name not in presets:
            raise ValueError(f"`preset` must be one of {tuple(presets)}, got {name!r}.")
        return presets[name](**overrides)

    def __post_init__(self):
        self.validated()  # a bad field is refused where the config is made, naming the field

    def replace(self, **changes) -> CDGSConfig:
        return replace(self, **changes).validated()

    def validated(self) -> CDGSConfig:
        """Checks every field; returns self. Raises ValueError naming the field, its value and what is allowed."""

        def positive_int(name, value):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                alias = f" ({_OUTPUTS_ALIAS})" if name == "num_outputs" else ""
                raise ValueError(f"`{name}`{alias} must be a positive int, got {value!r}.")

        def fraction(name, value, low_open=False):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            ok = ok and (0 < value <= 1 if low_open else 0 <= value <= 1)
            if not ok:
                allowed = "(0, 1]" if low_open else "[0, 1]"
                raise ValueError(f"`{name}` must be a number in {allowed}, got {value!r}.")

        if self.method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}, got {self.method!r}.")
        positive_int("num_candidates", self.num_candidates)
        if self.max_resample is not None:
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
                f"`num_outputs` ({_OUTPUTS_ALIAS}) {self.num_outputs} must be at most `num_candidates` "
                f"{self.num_candidates}: the outputs are the best of the population."
            )
        eta = self.eta
        if not isinstance(eta, (int, float)) or isinstance(eta, bool) or not (math.isfinite(eta) and eta >= 0):
            raise ValueError(f"`eta` must be a finite float >= 0, got {eta!r}.")
        if self.composition is not None and self.composition not in COMPOSITIONS:
            raise ValueError(f"`composition` must be None or one of {COMPOSITIONS}, got {self.composition!r}.")
        for name, allowed in (("selection", SELECTIONS), ("prune_score", PRUNE_SCORES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"`{name}` must be one of {allowed}, got {getattr(self, name)!r}.")
        positive_int("prune_every", self.prune_every)
        fraction("global_view_end", self.global_view_end)
        fraction("global_view_weight", self.global_view_weight, low_open=True)
        if self.blend is not None and self.blend not in BLEND_MODES:
            raise ValueError(f"`blend` must be None or one of {BLEND_MODES}, got {self.blend!r}.")
        between = self.resample_between
        if between is not None:
            ok = isinstance(between, (tuple, list)) and len(between) == 2
            ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in between)
            if not (ok and 0 <= between[0] < between[1] <= 1):
                raise ValueError(
                    f"`resample_between` must be None or (start, end) with 0 <= start < end <= 1, got {between!r}."
                )
        if self.harmonize_from is not None:
            h = self.harmonize_from
            if not (isinstance(h, (int, float)) and not isinstance(h, bool) and 0 <= h <= 1):
                raise ValueError(f"`harmonize_from` must be None or a number in [0, 1] (1: no pass), got {h!r}.")
            if h < 1 and self.effective_composition != "sequential":
                raise ValueError(
                    f"`harmonize_from` acts on the sequential composition only; this config composes "
                    f"{self.effective_composition!r} (method={self.method!r}): leave it None, or use "
                    f"composition='sequential'."
                )
        positive_int("harmonize_resample", self.harmonize_resample)
        if self.harmonize_stride is not None:
            positive_int("harmonize_stride", self.harmonize_stride)
        if self.held_positions not in HELD_POSITIONS:
            raise ValueError(f"`held_positions` must be one of {HELD_POSITIONS}, got {self.held_positions!r}.")
        w = self.reconstruction_weight
        if not (isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w > 0):
            raise ValueError(f"`reconstruction_weight` must be a finite number > 0, got {w!r}.")
        return self

    @property
    def effective_composition(self) -> str:
        """``method="spotdiffusion"`` composes with shifted tiles and ``method="sequential"`` window by window,
        whatever ``composition`` says; the other methods use ``composition``."""
        forced = {"spotdiffusion": "spot", "sequential": "sequential"}
        if self.method in forced:
            return forced[self.method]
        if self.composition is not None:
            return self.composition
        return "sequential" if self.method == "cdgs" else "overlap"

    @property
    def effective_max_resample(self) -> int:
        """U_T: ``max_resample``, or when None the method's default: 10 (the paper's) for ``resample`` and for
        ``cdgs`` on a parallel composition, 1 (no resampling) for the sequential composition and the others."""
        if self.max_resample is not None:
            return self.max_resample
        parallel = self.effective_composition in ("overlap", "spot")
        return 10 if self.method == "resample" or (self.method == "cdgs" and parallel) else 1

    @property
    def num_elites(self) -> int:
        return max(1, round(self.elite_fraction * self.num_candidates))

    def num_inversion_steps(self, num_steps: int) -> int:
        p = self.inversion_steps if self.inversion_steps is not None else round(self.inversion_fraction * num_steps)
        return max(2, min(int(p), num_steps))

    def resample_at(self, step_index: int, num_steps: int) -> int:
        if self.method in ("multidiffusion", "spotdiffusion"):
            return 1
        if self.resample_between is not None:
            start, end = self.resample_between
            if not start <= step_index / num_steps < end:
                return 1
        return resample_count(self.resample_schedule, step_index, num_steps, self.effective_max_resample)

    def prunes_at(self, step_index: int, num_steps: int) -> bool:
        """Whether step ``step_index`` prunes. Never the last step: no noise follows it, so refilled copies could
        not diverge (the final ranking already chooses among the finished population)."""
        if self.method != "cdgs" or step_index >= num_steps - 1:
            return False
        if self.selection == "candidate" and self.num_elites >= self.num_candidates:
            return False
        progress = step_index / num_steps
        if not self.exploration_end <= progress < self.pruning_end:
            return False
        first = math.ceil(self.exploration_end * num_steps - 1e-9)
        return (step_index - first) % self.prune_every == 0

    @property
    def effective_harmonize_from(self) -> float:
        """``harmonize_from``, or when None the method's default: 0.8 for ``cdgs`` on the sequential composition
        (chosen on the smooth worlds, README), 1.0 (no pass) otherwise."""
        if self.harmonize_from is not None:
            return float(self.harmonize_from)
        return 0.8 if self.method == "cdgs" and self.effective_composition == "sequential" else 1.0

    def harmonize_level(self, num_steps: int) -> int | None:
        """The step the harmonisation pass starts from (None: no pass); always leaves at least one step."""
        start = self.effective_harmonize_from
        if start >= 1:
            return None
        return min(round(start * num_steps), num_steps - 1)

    def harmonization(self) -> CDGSConfig:
        """The parallel composition the harmonisation pass runs: overlap averaging, U = ``harmonize_resample`` at
        every step, no pruning (the search has chosen the layout)."""
        return replace(
            self,
            method="resample",
            composition="overlap",
            max_resample=self.harmonize_resample,
            resample_schedule="constant",
            resample_between=None,
            harmonize_from=None,
            blend=self.blend or "feathered",
        ).validated()

    def scores_final(self) -> bool:
        return self.final_scoring == "always" or (
            self.final_scoring == "auto" and self.num_candidates > self.num_outputs
        )

    def as_dict(self) -> dict:
        """Every field (a callable schedule as ``"custom"``), with ``composition`` and ``max_resample`` resolved."""
        out = {
            f.name: (getattr(self, f.name) if not callable(getattr(self, f.name)) else "custom") for f in fields(self)
        }
        out.update(
            composition=self.effective_composition,
            max_resample=self.effective_max_resample,
            harmonize_from=self.effective_harmonize_from,
        )
        return out


@dataclass
class Anchors:
    """Fixed clean values at some positions (e.g. the start and goal of a chain), inpainted at every level.

    Attributes:
        mask: bool tensor broadcastable to the latent, True where the value is fixed.
        values: clean values broadcastable to the latent (only read where ``mask`` is True).
    """

    mask: torch.Tensor
    values: torch.Tensor

    def hold(self, sample: torch.Tensor) -> torch.Tensor:
        """The anchored positions set to their clean values exactly."""
        return torch.where(self.mask.to(sample.device), self.values.to(sample).expand_as(sample), sample)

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
EstimateCallback = Callable[[int, torch.Tensor], None]
ScheduleStartCallback = Callable[[int], None]


def _default_progress(total: int):
    return tqdm(total=total, desc="CDGS", leave=False)


def inversion_levels(scheduler: ResamplingScheduler, config: CDGSConfig) -> list[int]:
    """The P sampling levels the inversion visits, from the clean end towards noise. A zero-SNR level (``abar = 0``,
    CogVideoX's first) has no finite DDIM inversion and is never included, so P is capped below it."""
    n = scheduler.num_steps
    levels = [k for k in range(n - 1, n - 1 - config.num_inversion_steps(n), -1) if scheduler.abar(k) > 0]
    if len(levels) < 2:
        raise ValueError(
            f"the curvature score needs 2 inversion levels with noise level abar > 0; this schedule of {n} steps has "
            f"{len(levels)} among the last {config.num_inversion_steps(n)}: use more `num_inference_steps`."
        )
    return levels


def _curvature(predict, windows, rows, scheduler, compositor, config, phase: str) -> torch.Tensor:
    """`(N, *window)` clean windows with their rows -> `(N,)` inversion curvature (Eq. 4), all in batches."""
    levels = inversion_levels(scheduler, config)
    abars = [scheduler.abar(k) for k in levels]
    timesteps = [scheduler.timesteps[k] for k in levels]

    def evaluate(w, t, r):
        return compositor.evaluate(predict, w, t, r, phase=phase)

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
    g = _curvature(predict, compositor.split(clean), rows, scheduler, compositor, config, phase)
    g = g.reshape(clean.shape[0], compositor.num_windows)
    return g if per_window else aggregate_scores(g, config.score_aggregation)


class _Composer:
    """The composed model output of one evaluation: overlapping windows, or SpotDiffusion's shifted tiles (a new
    shift at every evaluation, resampling iterations included), plus the global view while it is on."""

    def __init__(self, compositor: WindowCompositor, scheduler: ResamplingScheduler, config: CDGSConfig):
        self.base = compositor.with_blend(config.blend or "uniform")
        self.scheduler = scheduler
        self.config = config
        self.spot = config.effective_composition == "spot"
        self.count = 0
        self._tilings: dict[int, WindowCompositor] = {}

    def __call__(self, predict, model_in, t, i: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        window_out = None
        if self.spot:
            axis = self.base.chain_axis
            plan = self.base.plans[axis]
            shift = int((self.count * _GOLDEN) % 1.0 * plan.window)
            self.count += 1
            if shift not in self._tilings:
                tiling = shifted_tiling(plan.length, plan.window, shift, circular=plan.circular)
                self._tilings[shift] = self.base.with_plan(axis, tiling)
            out = self._tilings[shift].compose(predict, model_in, t)[0]
        else:
            out, window_out = self.base.compose(predict, model_in, t)
        c = self.config
        weight = global_view_weight(i, self.scheduler.num_steps, c.global_view_weight, c.global_view_end)
        if weight > 0:
            out = apply_global_view(predict, out, model_in, i, self.scheduler, self.base, weight)
        return out, window_out


class _Population:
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


def _prune(predict, score_predict, x, out, window_out, model_in, i, t, scheduler, compositor, config, groups, pop):
    """One prune: rank (whole candidates or window splices), rebuild the population. Returns the new latents, model
    outputs, a `(G * B,)` bool mask of refilled copies (they take a diverging step), the record's scores and the
    survivors (source row of every new candidate; None for splices)."""
    b = config.num_candidates
    abar = scheduler.abar(i)
    need_windows = config.selection == "window" or config.prune_score == "disagreement"
    if need_windows and window_out is None:  # spot composition: score on the overlapping plan (counted as prune)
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
    interrupt: Callable[[], bool] | None = None,
    score_predict: WindowPredictor | None = None,
    group: SearchGroup | None = None,
    estimate_callback: EstimateCallback | None = None,
    prune_callback: Callable[[StepRecord], None] | None = None,
    schedule_start_callback: ScheduleStartCallback | None = None,
) -> SearchResult:
    """Denoises a population of composed latents with resampling and pruning (the parallel compositions), or hands
    the sequential composition to the window-by-window loop (``composition="sequential"``).

    Args:
        predict: the window denoiser ``predict(windows, t, rows) -> model_output`` (guidance already applied).
        latents: `(G * B, *S)` initial noise at level 0, in the scheduler's sample space (e.g. scaled by
            ``init_noise_sigma``); G prompt groups of B = ``config.num_candidates`` candidates each, group-major.
        scheduler: the wrapped sampling scheduler (timesteps set).
        compositor: window plan(s) over ``latents`` and the batching budget.
        config: the search settings (validated here).
        generator: one ``torch.Generator`` or one per row of ``latents``; the only source of randomness.
        anchors: positions held at fixed clean values, inpainted with matched noise at every level.
        step_callback: ``step_callback(i, t, latents)`` after every denoising step, as diffusers' loops call
            ``callback_on_step_end``: ``i`` is the step's index in the schedule (``0 .. T - 1``) and ``t`` its
            timestep; what it returns (not None) replaces ``latents``. ``latents`` is always the full population
            `(G * B, *S)`. The parallel compositions call it once per step. The sequential composition runs the
            schedule once per window, so it calls it at every step of every window (``i`` restarting at 0 for each
            window; a window wholly inside the anchors is skipped, with no steps and no calls) and then at the
            harmonisation pass's steps (``i`` from its start level to ``T - 1``). There ``latents`` is the canvas as
            the sequence stands: finished positions clean, the window being denoised at level ``i + 1``, positions
            still to come as their starting noise; a returned tensor is read back the same way (a change to a
            finished position applies to the finished latents and, inside the current window, from its next
            inpainting on).
        progress_bar: ``progress_bar(total)`` returning a tqdm-like context (default: tqdm).
        guidance: ``guidance(i, t, latents) -> latents`` applied at the start of every step, before the model is
            asked (e.g. SyncDiffusion's perceptual gradient step); None for none.
        interrupt: ``interrupt() -> bool`` asked before every step (diffusers' ``pipe._interrupt``): once True, no
            further model call is made and the latents as they are come back, unranked (``scores`` None).
        score_predict: the denoiser the curvature scores ask (prunes and the final ranking); default ``predict``.
            The pipelines pass one at a fixed guidance scale, so that under a dynamic CFG schedule every score of a
            call is measured in the same field.
        group: a :class:`~cdgs_gen.parallel.SearchGroup` to spread this one search over the processes of a
            torch.distributed group (candidate or window parallelism; every process makes the same call and gets
            the same result); None for one process.
        estimate_callback: ``estimate_callback(i, x0)`` with the population's Tweedie estimate of the clean sample
            `(G * B, *S)` (paper Eq. 2, from the composed output already computed: no extra model call) after the
            model is asked at step ``i``; in the sequential composition, after each window, with the finished
            positions (``i`` = windows done). For previews of the search (``cdgs-gen app``).
        prune_callback: ``prune_callback(record)`` after each prune with its :class:`StepRecord` (every candidate's
            score, the survivors), while the search runs.
        schedule_start_callback: ``schedule_start_callback(i)`` each time a run of the schedule starts at step
            ``i``: once with 0 in the parallel compositions; in the sequential one before every window (0) and
            before the harmonisation pass (its start level). The pipelines use it to give every window's schedule
            the parent's per-step state (a CFG-cutoff callback turns guidance off at the same fraction of every
            window's schedule).

    Returns:
        A :class:`SearchResult` with the best ``num_outputs`` per group first.
    """
    config.validated()
    scheduler.check_eta(config.eta)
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
    hooks = _Hooks(
        step_callback,
        progress_bar or _default_progress,
        guidance,
        interrupt,
        score_predict or predict,
        estimate_callback,
        prune_callback,
        schedule_start_callback,
    )
    if group is not None and not isinstance(group, SearchGroup):
        raise ValueError(f"`group` must be a cdgs_gen.SearchGroup or None, got {type(group).__name__}.")
    pop = _Population(group, latents.shape[0])
    if group is None:
        return _search(predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop)
    group.check_population(latents.shape[0])
    group.phase, group.step, group.device = "setup", -1, latents.device
    group.check_same(latents, "latents")
    compositor.share = group
    compositor.share_candidates = latents.shape[0] if group.mode == "candidates" else None
    try:
        return _search(predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop)
    finally:
        compositor.share, compositor.share_candidates = None, None


def _search(predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop) -> SearchResult:
    """The loop of :func:`guided_search` once its inputs are checked (``pop``: this process's share, if any)."""
    if config.effective_composition == "sequential":
        return _sequential_generation(predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop)
    groups = latents.shape[0] // config.num_candidates
    x = latents
    if anchors is not None:
        x = anchors.inpaint(x, 0, scheduler, generator)
    history: list[StepRecord] | None = [] if config.return_history else None
    with hooks.progress_bar(scheduler.num_steps) as bar:
        hooks.schedule_started(0)
        x, interrupted = _parallel_steps(
            predict, x, 0, scheduler, compositor, config, generator, anchors, hooks, pop, bar, history
        )
    return _finish(hooks.score_predict, x, scheduler, compositor, config, groups, history, pop, interrupted)


def _parallel_steps(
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
    groups = x.shape[0] // config.num_candidates
    n = scheduler.num_steps
    compose = _Composer(compositor, scheduler, config)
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
            out, window_out = compose(predict, model_in, t, i)
            if u < resample - 1:
                x_next = scheduler.step(out, i, x, generator, eta=config.eta)
                if anchors is not None:
                    x_next = anchors.inpaint(x_next, i + 1, scheduler, generator)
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
            x = anchors.inpaint(x, i + 1, scheduler, generator)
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


def _finish(predict, x, scheduler, compositor, config, groups, history, pop, interrupted=False) -> SearchResult:
    """Final ranking: the best ``num_outputs`` distinct candidates per group first (none after an interrupt)."""
    b = config.num_candidates
    scores = None
    k = config.num_outputs
    order = torch.arange(k, device=x.device).expand(groups, k)
    pop.at("final", scheduler.num_steps)
    if config.scores_final() and not interrupted:
        all_scores = score_candidates(predict, x, scheduler, compositor, config, phase="final")
        all_scores = pop.gather(all_scores).reshape(groups, b)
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


def _sequential_generation(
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
    window, with that window's latents. After an ``interrupt`` the finished windows come back (the
    positions no window finished are zero), unranked.
    """
    step_callback, guidance, interrupt, score_predict = (
        hooks.step_callback,
        hooks.guidance,
        hooks.interrupt,
        hooks.score_predict,
    )
    b = config.num_candidates
    groups = latents.shape[0] // b
    n = scheduler.num_steps
    batch = latents.shape[0]
    rows_all = compositor.rows(batch, latents.device)
    m_total = compositor.num_windows
    noise = latents
    cumulative = torch.zeros(batch, dtype=torch.float64, device=latents.device)
    prunes = config.method == "cdgs" and config.num_elites < b
    finished = torch.zeros(1, *latents.shape[1:], dtype=torch.bool, device=latents.device)
    clean = torch.zeros_like(latents)
    if anchors is not None:
        finished = finished | anchors.mask.to(latents.device).expand_as(finished)
        clean = anchors.hold(clean)
    progress = hooks.progress_bar
    history: list[StepRecord] | None = [] if config.return_history else None
    order = window_order(compositor, finished)
    harmonize_at = config.harmonize_level(n)
    with progress(m_total * n + (n - harmonize_at if harmonize_at is not None else 0)) as bar:
        for k, m in enumerate(order):
            rows = rows_all.select(torch.arange(batch, device=latents.device) * m_total + m)
            where = _window_index(compositor, m, latents.device)
            held = finished[where].expand(batch, *compositor.window_shape(latents.shape))
            held_values = clean[where]
            if bool(held.all()):  # inside the anchors: nothing to generate, no model call
                bar.update(n)
                continue
            window_anchor = Anchors(mask=held, values=held_values)
            x = window_anchor.inpaint(noise[where], 0, scheduler, generator)
            scheduler.reset_history()
            hooks.schedule_started(0)
            bar.set_postfix(window=f"{k + 1}/{m_total}", phase="sample", refresh=False)
            for i in range(n):
                pop.at("step", k * n + i)
                if pop.interrupted(interrupt):
                    return _finish(
                        score_predict, clean, scheduler, compositor, config, groups, history, pop, interrupted=True
                    )
                t = scheduler.timesteps[i]
                if guidance is not None:  # per-step hooks (dynamic CFG) see the window being denoised
                    x = guidance(i, t, x)
                resample = config.resample_at(i, n)
                for u in range(resample):
                    if config.held_positions == "reconstruction":
                        out = reconstruction_guided_output(
                            predict, x, i, t, rows, window_anchor, scheduler, compositor, config.reconstruction_weight
                        )
                    else:
                        out = compositor.evaluate(predict, scheduler.model_input(x, i), t, rows)
                    x_next = window_anchor.inpaint(
                        scheduler.step(out, i, x, generator, eta=config.eta), i + 1, scheduler, generator
                    )
                    if u < resample - 1:
                        x = scheduler.renoise(x_next, i, generator)
                        scheduler.reset_history()
                x = x_next
                if step_callback is not None:
                    canvas = _write_window(
                        torch.where(finished, clean, noise), torch.where(held, held_values, x), where
                    )
                    changed = step_callback(i, t, canvas)
                    if changed is not None:  # read back as shown: finished -> clean, window -> x, the rest -> noise
                        in_window = _write_window(torch.zeros_like(finished), torch.ones_like(held[:1]), where)
                        clean = torch.where(finished, changed, clean)
                        held_values = torch.where(held, changed[where], held_values)
                        window_anchor = Anchors(mask=held, values=held_values)
                        x = torch.where(held, x, changed[where])
                        noise = torch.where(finished | in_window, noise, changed)
                if history is not None:
                    history.append(StepRecord(step=k * n + i, timestep=float(t), resample=resample, pruned=False))
                bar.update()
            clean = _write_window(clean, torch.where(held, held_values.to(x), x), where)
            finished = _write_window(finished, torch.ones_like(held[:1]), where)
            if prunes and k < m_total - 1 and k % config.prune_every == 0:
                # guided search over the sequence: rank by the summed curvature of the finished windows, keep the K
                # best, refill; the copies draw fresh noise for the positions still to come, so they diverge
                pop.at("prune", k * n + n - 1)
                bar.set_postfix(window=f"{k + 1}/{m_total}", phase="prune", refresh=True)
                g = _curvature(score_predict, clean[where], rows, scheduler, compositor, config, phase="prune")
                cumulative = cumulative + pop.gather(g).double()
                scores = cumulative.reshape(groups, b)
                index = refill_index(distinct_elites(scores, pop.digests(clean), config.num_elites), b)
                copies = refill_copies(b, config.num_elites, groups, latents.device)
                copies = copies.reshape(-1, *([1] * (latents.ndim - 1)))
                fresh = randn_tensor(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
                clean, cumulative = pop.take(clean, index), cumulative[index]
                noise = torch.where(copies, fresh * scheduler.init_noise_scale, pop.take(noise, index))
                record = StepRecord(
                    step=k * n + n - 1,
                    timestep=float(scheduler.timesteps[-1]),
                    resample=config.resample_at(n - 1, n),
                    pruned=True,
                    scores=scores.tolist(),
                    survivors=index.tolist(),
                )
                if history is not None:
                    history[-1] = record
                if hooks.prune_callback is not None:
                    hooks.prune_callback(record)
            if hooks.estimate_callback is not None:
                hooks.estimate_callback(k + 1, clean)
        if harmonize_at is None:
            bar.set_postfix(window=f"{m_total}/{m_total}", phase="rank", refresh=True)
            return _finish(score_predict, clean, scheduler, compositor, config, groups, history, pop)
        return _harmonize_and_finish(
            predict, clean, harmonize_at, scheduler, compositor, config, generator, anchors, hooks, pop, bar, history
        )


def _harmonize_and_finish(
    predict, clean, level, scheduler, compositor, config, generator, anchors, hooks, pop, bar, history
) -> SearchResult:
    """The harmonisation pass and the final ranking, in the order ``harmonize_population`` says: every candidate
    harmonised, then ranked (the ranking sees the pass's outcome), or the ranked outputs harmonised (each returned row
    keeps its candidate's generator and conditioning)."""
    groups = clean.shape[0] // config.num_candidates
    # the step callback sees the pass's steps (diffusers' meaning: one call per denoising step); the estimate hook
    # keeps its sequential meaning (one call per finished window)
    hooks = replace(hooks, estimate_callback=None)

    def run(pass_predict, latents, pass_generator):
        return _harmonization_pass(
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
        harmonized, interrupted = run(predict, clean, generator)
        # after an interrupt: the composites as the sequence left them (the pass's latents are still noisy)
        final = clean if interrupted else harmonized
        return _finish(hooks.score_predict, final, scheduler, compositor, config, groups, history, pop, interrupted)
    result = _finish(hooks.score_predict, clean, scheduler, compositor, config, groups, history, pop)
    offsets = torch.arange(groups, device=result.population_index.device)[:, None] * config.num_candidates
    picked = (result.population_index + offsets).reshape(-1)  # each returned row's population row
    if isinstance(generator, list):
        generator = [generator[j] for j in picked.tolist()]

    def pass_predict(windows, t, window_rows):
        # the model's conditioning is chosen by population row (prompt group = row // B): name each row's own
        own = picked.to(windows.device)[window_rows.sample_index]
        return predict(windows, t, replace(window_rows, sample_index=own))

    latents, interrupted = run(pass_predict, result.latents, generator)
    if interrupted:
        return result
    return replace(result, latents=latents, stats=pop.total(compositor.stats))


def _harmonization_pass(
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
        return _parallel_steps(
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
    hooks = _Hooks(None, _default_progress, None, None, predict)
    pop = _Population(None, latents.shape[0])
    with _default_progress(scheduler.num_steps - level) as bar:
        out, _ = _harmonization_pass(
            predict, latents, level, scheduler, compositor, config, generator, anchors, hooks, pop, bar, None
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


def reconstruction_guided_output(
    predict: WindowPredictor,
    x: torch.Tensor,
    i: int,
    t: torch.Tensor,
    rows,
    held: Anchors,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    weight: float,
) -> torch.Tensor:
    """The model output at level ``i`` for windows ``x`` whose ``held`` positions are known, with reconstruction
    guidance (Ho et al. 2022, Sec. 3.1) on the other positions: x0_b <- x0_b - (w_r sqrt(abar) / 2) grad_{x_b}
    ||x_a - x0_a(x)||^2, the gradient taken through the model at the VP input; returned as the model output that
    implies the guided x0, so any scheduler step takes it. Held positions keep the model's own estimate (the loop
    replaces them by their noised values anyway)."""
    abar = scheduler.abar(i)
    mask = held.mask.to(x.device)
    if not bool(mask.any()):  # nothing held (the first window): the plain model output
        return compositor.evaluate(predict, scheduler.model_input(x, i), t, rows)
    with torch.enable_grad():
        model_in = scheduler.model_input(x, i).detach().requires_grad_(True)
        out = compositor.evaluate(predict, model_in, t, rows)
        x0 = scheduler.predict_x0(out, model_in, abar)
        error = (x0 - held.values.to(x0)).masked_fill(~mask, 0.0).pow(2).sum()
        (grad,) = torch.autograd.grad(error, model_in)
    # a backward pass costs about two forward ones: counted so that cost comparisons stay honest
    compositor.stats.add(2 * len(rows), 0, "guidance")
    x0 = x0.detach()
    if abar <= 0 or abar >= 1:  # zero SNR: no gradient signal (sqrt(abar) = 0); clean: nothing to guide
        return out.detach()
    guided = torch.where(mask, x0, x0 - weight * math.sqrt(abar) / 2 * grad)
    return model_output_from_x0(guided, model_in.detach(), abar, scheduler.prediction_type).to(out.dtype)


def window_order(compositor: WindowCompositor, fixed: torch.Tensor) -> list[int]:
    """The order in which the sequential loop generates the windows: outward from the first fixed (anchored) run of
    positions along the chained axis, nearest first (around the circle for a 360-degree plan), ties left to right.
    With nothing fixed, or a run at the left edge, that is left to right.

    Growing from one run only means the generated part is always one piece that continues the first anchor; another
    anchor further on is met once, by the window that bridges to it (as the right end of a chain held at both ends
    is), never by two pieces grown towards each other. ``fixed``: a bool tensor broadcastable to one latent
    `(1, *S)`."""
    m_total = compositor.num_windows
    axis = compositor.chain_axis
    plan = compositor.plans[axis]
    dims = [d for d in range(fixed.ndim) if d != axis]
    anchored = torch.nonzero(fixed.any(dim=dims).reshape(-1)).flatten().cpu()
    if anchored.numel() == 0:
        return list(range(m_total))
    gaps = torch.nonzero(anchored.diff() > 1).flatten()
    anchored = anchored[: int(gaps[0]) + 1] if gaps.numel() else anchored  # the first run
    distance = []
    for m in range(m_total):
        positions = plan.index[m % plan.num_windows].cpu()  # the chain plan is the fastest-varying in m
        gap = (positions[:, None] - anchored[None, :]).abs()
        if plan.circular:
            gap = torch.minimum(gap, plan.length - gap)
        distance.append(int(gap.min()))
    return sorted(range(m_total), key=lambda m: (distance[m], m))


@dataclass(frozen=True)
class _Hooks:
    """The caller's hooks into one search run (see :func:`guided_search`), defaults filled in."""

    step_callback: StepCallback | None
    progress_bar: Callable[[int], contextlib.AbstractContextManager]
    guidance: LatentGuidance | None
    interrupt: Callable[[], bool] | None
    score_predict: WindowPredictor
    estimate_callback: EstimateCallback | None = None
    prune_callback: Callable[[StepRecord], None] | None = None
    schedule_start_callback: ScheduleStartCallback | None = None

    def schedule_started(self, first: int) -> None:
        if self.schedule_start_callback is not None:
            self.schedule_start_callback(first)


def _window_index(compositor: WindowCompositor, m: int, device) -> tuple:
    """An index tuple that picks window ``m``'s positions out of a full latent `(B, *S)`, giving `(B, *window)` (the
    windowed axes stay in place: there is one of them, or they are adjacent, as a panorama's H and W)."""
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
        index[dim] = plan.index[per_axis[k]].to(device).reshape(shape)
    return tuple(index)


def _write_window(full: torch.Tensor, window: torch.Tensor, index: tuple) -> torch.Tensor:
    """Writes window values `(B, *window)` into a copy of ``full`` `(B, *S)` at ``index``."""
    out = full.clone()
    out[index] = window.to(out.dtype)
    return out
