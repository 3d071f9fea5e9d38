"""The search's one configuration: :class:`CDGSConfig`, its fields, checks and presets. How a call's arguments
become one (the precedence of ``method``, ``num_candidates``, ``search``, a preset and the knobs): :mod:`.resolve`."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from .pruning import SCORE_AGGREGATIONS
from .resampling import RESAMPLE_SCHEDULES, ResampleSchedule, resample_count
from .windows import BLEND_MODES

METHODS = ("multidiffusion", "resample", "cdgs", "spotdiffusion", "sequential", "syncdiffusion")
# What each kind of pipeline offers: SyncDiffusion's LPIPS guidance is defined on images (panoramas only).
METHODS_BY_KIND = {"panorama": METHODS, "video": tuple(m for m in METHODS if m != "syncdiffusion")}
# B for ``num_candidates=None`` under ``method="cdgs"`` (grown to hold every output); one per output otherwise.
DEFAULT_POPULATION = 4
DEFAULT_SEARCH_FRACTION = 0.3
DEFAULT_HARMONIZE_FROM = 0.75  # the pass's start (0.8 before stop 51, and still with anchors: search.py)
FINAL_SCORING = ("auto", "always", "never")
SELECTIONS = ("candidate", "window")
PRUNE_SCORES = ("curvature", "disagreement")
COMPOSITIONS = ("overlap", "spot", "sequential")
HELD_POSITIONS = ("replace", "reconstruction", "anchored")
RECONSTRUCTION_GRADIENTS = ("finite_difference", "backward")
RECONSTRUCTION_SCHEDULES = ("rising", "constant")
RANKINGS = ("prunes", "inversion")
# What the pipelines call ``num_outputs``, named in its errors so a pipeline user recognises the argument.
_OUTPUTS_ALIAS = "the pipelines' num_images_per_prompt / num_videos_per_prompt"


@dataclass
class CDGSConfig:
    """Everything that shapes the search, validated in one place.

    The defaults were chosen on the synthetic worlds (``cost_bench``, ``length_bench``, docs/cost.md): ``cdgs``
    generates the windows in sequence, each continuing the finished ones, on 0.3 of the schedule's levels, with a
    population of B = 4, the K = 2 best kept after every window by the one-level score from 4 steps up (the noise
    estimate on the clean window; the pipelines resolve ``"auto"`` so: :func:`cdgs_gen.few_steps.at_steps`); then the
    candidate whose worst window scores best is harmonised from 0.75 of the schedule (0.8 with anchors) by the
    parallel composition (four-fold overlap, feathered weights, U = 2), the winner alone -- coherent on every seed in
    twenty at 1x, 2x and 4x length on the synthetic worlds but for one, and seamless on the smooth ones, for about
    2.3-2.5x multidiffusion's evaluations; windows that hold a user's anchor are guided by reconstruction. At one
    window the call is the parent's (:meth:`at_one_window`). Presets: :meth:`full_search` (the default before stop 39,
    about 8x), :meth:`short_search` (about 2x), :meth:`paper_panorama` / :meth:`paper_video` (the paper's).

    Attributes:
        method: ``"cdgs"``, ``"multidiffusion"``, ``"resample"``, ``"spotdiffusion"`` (multidiffusion on shifted
            tiles), ``"sequential"`` (windows in sequence, no pruning) or ``"syncdiffusion"`` (multidiffusion whose
            steps are guided by the caller's ``guidance`` hook: the panorama pipelines' LPIPS gradient).
        num_candidates: population size B per prompt; None: the method's default (:attr:`population`): 4 for
            ``cdgs`` (at least ``num_outputs``), one per output for the others, so a baseline costs the same whether
            it is named by ``method=`` or by a config.
        elite_fraction: K = max(1, round(elite_fraction * B)) elites survive each pruning step; in (0, 1].
        max_resample: U_T, the most resampling iterations per step; None: 10 (the paper's) for ``resample`` and for
            ``cdgs`` on a parallel composition, else 1.
        resample_schedule: ``"paper"`` (U grows as ceil((T-t+1)/T * U_T)), ``"constant"`` or
            ``callable(step_index, num_steps) -> int``.
        exploration_end: k_e, progress fraction in [0, 1] where pruning starts.
        pruning_end: k_p, progress fraction in [k_e, 1] where pruning stops (1.0 prunes through the last step).
        inversion_fraction: P = max(2, round(inversion_fraction * T)) inversion steps when ``inversion_steps`` is None.
        inversion_steps: P as a count (1: the noise estimate's norm on the clean window), or ``"auto"``: 1 in the
            pipelines' sequential ``cdgs`` from 4 steps (:mod:`cdgs_gen.few_steps`), else 3 where 3 levels span
            ``inversion_depth`` at a stride >= 4 (T >= 24 at 0.3), else 4 (``3``: stop 51's default from 24 steps).
        inversion_depth: the fraction of the schedule a prune's P levels span from the clean end, evenly spaced
            (default 0.3: 49, 41, 33 of T = 50; 8, 7, 6, 5 of T = 9); None: P consecutive steps from the clean end
            (the paper's): a style switch is decided at high noise, which three clean-end steps do not see, and over
            half the schedule a trained network's curvature was too noisy to rank by (docs/results.md).
        final_inversion_depth: the same for the final ranking (default None: P consecutive steps from the clean
            end). The prunes have fixed every candidate's layout by then; what is left to choose between the
            harmonised candidates is fine detail, the seams, which the clean end sees and a deep inversion dilutes
            (on the smooth exact panorama the deep final ranking returned visibly more seamed candidates).
        score_aggregation: how the final ranking, and the parallel composition's prunes, turn a candidate's window
            curvatures into its score: ``"max"`` (default: its worst window), ``"sum"`` (the paper's) or ``"mean"``.
            Coherence is a weakest-link property (one window out of distribution fails the sample), and a sum over M
            windows dilutes one bad window in the noise of the other M - 1, a noise that grows with the length:
            with a trained network's noisier curvature the sum returned a switched candidate where a coherent one
            was in the population (``python -m cdgs_gen.eval.benchmarks.ranking_bench``, README). The sequential
            composition's prunes rank by each candidate's running sum over its finished windows whatever this says
            (each prune adds the newest window's score; a running max would let a window every candidate shares
            hide the newest one).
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
        prune_score: ``"curvature"`` (the paper's inversion curvature, P model calls per window) or
            ``"disagreement"`` (no model call: neighbouring windows' Tweedie estimates' disagreement on their overlaps;
            in the sequential search, with ``harmonize_tolerance=None``, each window's with the positions it holds,
            which ``rank_by="prunes"`` ranks by too; weaker than the curvature on trained networks, docs/cost.md).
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
        harmonize_from: sequential composition only: a progress fraction in [0, 1], 1 (no pass) or None (the method's
            default: 0.75 for ``cdgs``, 0.8 with anchors (:func:`~cdgs_gen.search.guided_search`), no pass for the
            ``sequential`` baseline). When the sequence has fixed the layout, every candidate is forward-noised to that
            level (one exact draw) and finished by the parallel composition (then the final ranking chooses among the
            harmonised candidates), so every position is again the average of the windows covering it and the seams the
            sequence left where each window met the finished part are denoised away (an SDEdit of the composite). Costs
            (1 - harmonize_from) T x M' x ``harmonize_resample`` window evaluations per candidate (M' windows at
            ``harmonize_stride``); with ``harmonize_population=False`` per returned output.
        harmonize_resample: resampling iterations U at every step of the harmonisation pass (>= 1).
        harmonize_population: False (default): rank, then harmonise the best candidates best first (see
            ``harmonize_tolerance``); True (:meth:`full_search`): harmonise every candidate before the final
            ranking, which then sees every pass's outcome (B / num_outputs times the pass's price).
        harmonize_candidates: with ``harmonize_population=False``: R, at most how many of the best candidates (by
            the search's ranking) the pass renders. None: B with ``harmonize_tolerance`` set, else the outputs
            alone. At least ``num_outputs``, at most B.
        harmonize_tolerance: with ``harmonize_population=False``: best-first rendering. The best ``num_outputs``
            candidates are rendered and scored again the way the search's ranking scored them; a pass that flipped
            a decision the search made (a chain link, a style: docs/cost.md) leaves a window out of distribution and
            its score jumps, so while fewer than ``num_outputs`` rendered candidates kept their score within this
            factor of their score before the pass, the next-best candidate is rendered too (at most R); the best
            rendered ones return. 2.0 (default): on the toy chain a pass that kept the search's decisions moved the
            score by 0.98-1.60x, one that flipped a link by 3.6-4.7x (docs/cost.md). 0: render all R and
            return the best; ``math.inf``: never render another. None: render exactly R, and when R > num_outputs
            rank them again by the final inversion (the pre-stop-39 behaviour).
        held_positions: sequential composition: how a window continues the positions it holds (finished windows,
            anchors): ``"replace"`` (RePaint: they are replaced by the held values forward-noised, matched noise) or
            ``"reconstruction"`` (replaced, and the new positions' clean estimate follows the gradient of the held
            part's reconstruction error through the model's x0 estimate: Ho et al. 2022, "Video Diffusion Models",
            Sec. 3.1, x0_b - (w_r sqrt(abar) / 2) grad_{x_b} ||x_a - x0_a(x)||^2; its price: phase ``"guidance"``).
            ``"anchored"`` (default): guidance only in the windows that hold a user's anchor (photo, clip,
            keyframes), replacement elsewhere. With either, the harmonisation pass guides the windows that hold an
            anchor too. Under replacement a held frame is noise to the model (docs/seams.md).
        reconstruction_weight: w_r of reconstruction guidance (> 0; default 4: on a Gaussian chain with the exact
            score it gives the position after a held one its conditional law, 1 half of it; test_anchored_guidance).
        reconstruction_schedule: ``"rising"`` (default: w_r at low noise, rising to the weight exact conditioning
            needs at high noise, at most 4 w_r: reconstruction.rising_weight) or ``"constant"`` (w_r: stop 46).
        reconstruction_gradient: how guidance takes its gradient: ``"finite_difference"`` (default: one more forward
            pass per guided row, by the symmetry of a denoiser's Jacobian; no autograd, no activations kept) or
            ``"backward"`` (autograd; a backward pass, counted as two evaluations per row; exact for a network whose
            Jacobian is not symmetric). See :func:`cdgs_gen.reconstruction.guided_model_output`.
        harmonize_stride: the window stride of the harmonisation pass along the chained axis: a positive int at most
            the window, or None: a quarter of the window (at least 1), four-fold overlap. A finer stride than the
            plan's makes the gaps between positions alike: with two-fold overlap, a gap at a window border is inside
            one window, every other gap inside two.
        moving_windows: overlap composition: move the window grid at every model evaluation by an offset in
            ``[0, stride)`` (a Weyl sequence, no draw from the caller's generator), so window borders, where a
            network trained on whole windows is least accurate, fall on every position in turn instead of on the
            plan's gaps at every step (see :func:`cdgs_gen.windows.moved_overlap`); the run's last evaluation, whose
            estimate is almost all of the clean output, composes at sixteen-fold overlap (stride window / 16, at
            least 1: with the pass's default stride, four offsets at once). None: the method's default (off for a
            parallel composition, on for the harmonisation pass).
        search_fraction: sequential composition: the population searches the sequence on S = max(2, round(
            search_fraction x T)) evenly spread levels (halves up) of the schedule (DDIM steps between them,
            :mod:`cdgs_gen.short_schedule`), and the harmonisation pass renders the result at every level from
            ``harmonize_from``; in (0, 1], or None: the method's default, 0.3 for ``cdgs`` on the sequential
            composition with a pass, every level (1) otherwise. Needs a pass (``harmonize_from`` < 1) when below 1.
        rank_by: how the sequential composition's final ranking scores a finished candidate: ``"inversion"``
            (:meth:`full_search`: every window of the finished candidates inverted again, at
            ``final_inversion_depth``) or ``"prunes"`` (default: each window's score as the prune after it measured
            it -- a finished window never changes -- the last window's once it is finished, aggregated by
            ``score_aggregation``; no second inversion). The parallel compositions always rank by inversion.
    """

    method: str = "cdgs"
    num_candidates: int | None = None
    elite_fraction: float = 0.4
    max_resample: int | None = None
    resample_schedule: ResampleSchedule = "paper"
    exploration_end: float = 0.2
    pruning_end: float = 0.5
    inversion_fraction: float = 0.5
    inversion_steps: int | str | None = "auto"
    inversion_depth: float | None = 0.3
    final_inversion_depth: float | None = None
    score_aggregation: str = "max"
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
    harmonize_population: bool = False
    harmonize_candidates: int | None = None
    harmonize_tolerance: float | None = 2.0
    moving_windows: bool | None = None
    held_positions: str = "anchored"
    reconstruction_weight: float = 4.0
    reconstruction_gradient: str = "finite_difference"
    reconstruction_schedule: str = "rising"
    search_fraction: float | None = None
    rank_by: str = "prunes"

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
            inversion_depth=None,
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
        """This package's default video settings (the dataclass defaults; chosen on the synthetic worlds)."""
        return cls(**overrides).validated()

    @classmethod
    def full_search(cls, **overrides) -> CDGSConfig:
        """The default before stop 39, at about three times its price (7.6-8.3x multidiffusion's window evaluations
        on the synthetic worlds): the population searches every level, every candidate is harmonised, and the
        final ranking inverts every window of the harmonised candidates again."""
        full = dict(search_fraction=1.0, harmonize_population=True, rank_by="inversion", harmonize_tolerance=None)
        return cls(**{**full, "inversion_steps": 4, "harmonize_from": 0.8, **overrides}).validated()  # as it shipped

    @classmethod
    def short_search(cls, **overrides) -> CDGSConfig:
        """The short search as it shipped before stop 39 (2.0-2.1x multidiffusion on the synthetic worlds): the
        default's search, its pass at U = 1 rendering the winner alone; the trained panorama network's seams are
        0.1-0.2 higher than the default's and on the toy chain the pass flips links (docs/cost.md)."""
        short = dict(search_fraction=0.3, harmonize_resample=1, harmonize_population=False, rank_by="prunes")
        shipped = dict(harmonize_tolerance=None, inversion_steps=4, harmonize_from=0.8)
        return cls(**{**short, **shipped, **overrides}).validated()

    @classmethod
    def preset(cls, name: str, **overrides) -> CDGSConfig:
        """A named preset: ``"panorama"``, ``"video"``, ``"full_search"``, ``"short_search"``, ``"paper_panorama"``
        or ``"paper_video"``."""
        presets = {
            "panorama": cls.panorama,
            "video": cls.video,
            "full_search": cls.full_search,
            "short_search": cls.short_search,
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
        if self.num_candidates is not None:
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
        if self.inversion_steps not in (None, "auto") and (
            not isinstance(self.inversion_steps, int)
            or isinstance(self.inversion_steps, bool)
            or self.inversion_steps < 1
        ):
            raise ValueError(f"`inversion_steps` must be 'auto', None or an int >= 1, got {self.inversion_steps!r}.")
        if not (callable(self.resample_schedule) or self.resample_schedule in RESAMPLE_SCHEDULES):
            raise ValueError(
                f"`resample_schedule` must be one of {RESAMPLE_SCHEDULES} or a callable, "
                f"got {self.resample_schedule!r}."
            )
        if self.num_outputs > self.population:
            raise ValueError(
                f"`num_outputs` ({_OUTPUTS_ALIAS}) {self.num_outputs} must be at most `num_candidates` "
                f"{self.population}: the outputs are the best of the population."
            )
        eta = self.eta
        if not isinstance(eta, (int, float)) or isinstance(eta, bool) or not (math.isfinite(eta) and eta >= 0):
            raise ValueError(f"`eta` must be a finite float >= 0, got {eta!r}.")
        if self.composition is not None and self.composition not in COMPOSITIONS:
            raise ValueError(f"`composition` must be None or one of {COMPOSITIONS}, got {self.composition!r}.")
        one_of = {"score_aggregation": SCORE_AGGREGATIONS, "final_scoring": FINAL_SCORING, "rank_by": RANKINGS}
        one_of |= {"selection": SELECTIONS, "prune_score": PRUNE_SCORES, "held_positions": HELD_POSITIONS}
        one_of |= {"reconstruction_gradient": RECONSTRUCTION_GRADIENTS}
        one_of |= {"reconstruction_schedule": RECONSTRUCTION_SCHEDULES}
        for name, allowed in one_of.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"`{name}` must be one of {allowed}, got {getattr(self, name)!r}.")
        positive_int("prune_every", self.prune_every)
        for name in ("inversion_depth", "final_inversion_depth"):
            if getattr(self, name) is not None:
                fraction(name, getattr(self, name), low_open=True)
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
        if self.search_fraction is not None:
            fraction("search_fraction", self.search_fraction, low_open=True)
            if self.search_fraction < 1 and self.effective_composition != "sequential":
                raise ValueError(
                    f"`search_fraction` acts on the sequential composition only; this config composes "
                    f"{self.effective_composition!r}: leave it None."
                )
        if self.effective_search_fraction < 1 and self.harmonize_level(10**6) is None:
            raise ValueError(
                f"`search_fraction`={self.effective_search_fraction} searches on a short schedule, which needs the "
                "harmonisation pass to render the result at every level: set harmonize_from below 1, or "
                "search_fraction=1."
            )
        if self.harmonize_candidates is not None:
            positive_int("harmonize_candidates", self.harmonize_candidates)
            if not self.num_outputs <= self.harmonize_candidates <= self.population:
                raise ValueError(
                    f"`harmonize_candidates` must be in [num_outputs={self.num_outputs}, num_candidates="
                    f"{self.population}], got {self.harmonize_candidates!r}."
                )
            if self.harmonize_population:
                raise ValueError(
                    "`harmonize_candidates` chooses which candidates the pass renders when harmonize_population=False;"
                    " harmonize_population=True renders them all: leave it None."
                )
        t = self.harmonize_tolerance
        if t is not None and not (isinstance(t, (int, float)) and not isinstance(t, bool) and t >= 0):
            raise ValueError(
                f"`harmonize_tolerance` must be None or a number >= 0 (a factor on a candidate's score; 0 "
                f"renders every one of harmonize_candidates, math.inf only the outputs), got {t!r}."
            )
        if self.harmonize_stride is not None:
            positive_int("harmonize_stride", self.harmonize_stride)
        if self.moving_windows is not None:
            if not isinstance(self.moving_windows, bool):
                raise ValueError(f"`moving_windows` must be None or a bool, got {self.moving_windows!r}.")
            if self.moving_windows and self.effective_composition == "spot":
                raise ValueError(
                    "`moving_windows` moves an overlapping plan; method='spotdiffusion' (composition='spot') already "
                    "shifts its tiles at every evaluation: leave it None."
                )
        w = self.reconstruction_weight
        if not (isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w > 0):
            raise ValueError(f"`reconstruction_weight` must be a finite number > 0, got {w!r}.")
        free = self.prune_score == "disagreement" and self.effective_composition == "sequential"
        if free and self.rank_by == "prunes" and self.renders_best_first:  # the pass holds nothing to disagree with
            raise ValueError(
                f"`harmonize_tolerance`={self.harmonize_tolerance!r} rescores after the pass, which prune_score="
                "'disagreement' cannot in the sequential search: set harmonize_tolerance=None or rank_by='inversion'."
            )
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
    def population(self) -> int:
        """B: ``num_candidates``, or when None 4 for ``cdgs`` (grown to hold every output), one per output else."""
        if self.num_candidates is not None:
            return self.num_candidates
        return max(DEFAULT_POPULATION, self.num_outputs) if self.method == "cdgs" else self.num_outputs

    @property
    def num_elites(self) -> int:
        return max(1, round(self.elite_fraction * self.population))

    def num_inversion_steps(self, num_steps: int) -> int:
        p = self.inversion_steps if self.inversion_steps is not None else round(self.inversion_fraction * num_steps)
        if p == "auto":  # 3 levels where the depth spreads them at a stride measured to hold (stop 50), else 4
            p = 3 if replace(self, inversion_steps=3).inversion_stride(num_steps) >= 4 else 4
        return max(1 if isinstance(self.inversion_steps, int) else 2, min(int(p), num_steps))

    def inversion_stride(self, num_steps: int, phase: str = "prune") -> int:
        """Steps between consecutive inversion levels of a ``phase`` score (``"prune"``, or ``"final"``, which reads
        ``final_inversion_depth``): 1 (consecutive steps from the clean end) when the depth is None, else the stride
        that spreads the P levels over that fraction of the schedule: 8 for P = 3 over 0.3 of T = 50, 5 for P = 4."""
        if phase not in ("prune", "final"):
            raise ValueError(f"`phase` must be 'prune' or 'final', got {phase!r}.")
        depth = self.inversion_depth if phase == "prune" else self.final_inversion_depth
        p = self.num_inversion_steps(num_steps)
        if depth is None or p < 2:
            return 1
        return max(1, min(round(depth * num_steps / (p - 1)), (num_steps - 1) // (p - 1)))

    def resample_at(self, step_index: int, num_steps: int) -> int:
        if self.method in ("multidiffusion", "spotdiffusion", "syncdiffusion"):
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
        if self.selection == "candidate" and self.num_elites >= self.population:
            return False
        progress = step_index / num_steps
        if not self.exploration_end <= progress < self.pruning_end:
            return False
        first = math.ceil(self.exploration_end * num_steps - 1e-9)
        return (step_index - first) % self.prune_every == 0

    @property
    def effective_harmonize_from(self) -> float:
        """``harmonize_from``, or if None ``DEFAULT_HARMONIZE_FROM`` for sequential ``cdgs``, else 1.0 (no pass)."""
        if self.harmonize_from is not None:
            return float(self.harmonize_from)
        return DEFAULT_HARMONIZE_FROM if self.method == "cdgs" and self.effective_composition == "sequential" else 1.0

    @property
    def effective_search_fraction(self) -> float:
        """``search_fraction``, or when None the method's default: 0.3 for ``cdgs`` on the sequential composition
        with a pass to render the result (chosen on the synthetic worlds, docs/cost.md), 1 (every level) else."""
        if self.search_fraction is not None:
            return float(self.search_fraction)
        searches_short = self.method == "cdgs" and self.effective_composition == "sequential"
        return DEFAULT_SEARCH_FRACTION if searches_short and self.effective_harmonize_from < 1 else 1.0

    @property
    def renders_best_first(self) -> bool:
        """Whether the harmonisation pass renders best first (``harmonize_tolerance``): how many candidates it renders
        then depends on their scores, between ``num_outputs`` and :attr:`rendered_candidates`."""
        return (
            self.effective_composition == "sequential"
            and self.effective_harmonize_from < 1
            and not self.harmonize_population
            and self.harmonize_tolerance is not None
            and self.rendered_candidates > self.num_outputs
            and self.scores_final()
        )

    @property
    def rendered_candidates(self) -> int:
        """R, at most how many candidates the harmonisation pass renders when ``harmonize_population=False``."""
        if self.harmonize_candidates is not None:
            return self.harmonize_candidates
        return self.population if self.harmonize_tolerance is not None else self.num_outputs

    def search_levels(self, num_steps: int) -> int:
        """S, the levels the sequential search visits of a ``num_steps`` schedule (``num_steps``: all of them)."""
        fraction = self.effective_search_fraction
        if fraction >= 1:
            return num_steps
        return min(num_steps, max(2, math.floor(fraction * num_steps + 0.5 + 1e-9)))  # 8 of 28, not 9: docs/cost.md

    def at_one_window(self) -> CDGSConfig:
        """The config a call runs when its plan has one window (nothing to compose): the default ``cdgs`` (its
        population left to the method) becomes the parent's sampler -- one candidate per output, every level, no
        pass, no ranking -- so the call returns the parent's latents through the parent's model calls. A population
        asked for (``num_candidates``) or another method is kept: best-of-N at one window stays available."""
        if self.method != "cdgs" or self.num_candidates is not None:
            return self
        return self.replace(
            num_candidates=self.num_outputs, elite_fraction=1.0, harmonize_from=1.0, search_fraction=1.0
        )

    def at_few_steps(self) -> CDGSConfig:
        """The config the default runs on a schedule too short for the curvature score (fewer than two inversion
        levels: 1-2 flow-matching steps, FLUX.1 schnell's and the distilled models'): the windows and the
        harmonisation pass as usual, one candidate per output, nothing pruned or ranked (there is no score to rank
        by). A population asked for (``num_candidates``) or another method is kept, and refused with the reason."""
        if self.method != "cdgs" or self.num_candidates is not None:
            return self
        return self.replace(num_candidates=self.num_outputs, elite_fraction=1.0)

    def harmonize_level(self, num_steps: int) -> int | None:
        """The step the harmonisation pass starts from (None: no pass); always leaves at least one step."""
        start = self.effective_harmonize_from
        if start >= 1:
            return None
        return min(round(start * num_steps), num_steps - 1)

    def harmonization(self) -> CDGSConfig:
        """The parallel composition the harmonisation pass runs: overlap averaging, U = ``harmonize_resample`` at
        every step, no pruning (the search has chosen the layout)."""
        overlap = dict(method="resample", composition="overlap", resample_schedule="constant", resample_between=None)
        ours = dict(harmonize_from=None, harmonize_candidates=None, search_fraction=None)  # the pass's own: none
        moving = True if self.moving_windows is None else self.moving_windows
        blend = self.blend or "feathered"
        changes = dict(max_resample=self.harmonize_resample, blend=blend, moving_windows=moving)
        return replace(self, **overlap, **ours, **changes).validated()

    def scores_final(self) -> bool:
        return self.final_scoring == "always" or (self.final_scoring == "auto" and self.population > self.num_outputs)

    def as_dict(self) -> dict:
        """Every field (a callable schedule as ``"custom"``), with ``num_candidates``, ``composition``,
        ``max_resample`` and ``harmonize_from`` resolved."""
        out = {
            f.name: (getattr(self, f.name) if not callable(getattr(self, f.name)) else "custom") for f in fields(self)
        }
        out.update(
            num_candidates=self.population,
            composition=self.effective_composition,
            max_resample=self.effective_max_resample,
            harmonize_from=self.effective_harmonize_from,
            search_fraction=self.effective_search_fraction,
        )
        return out


PRESETS = ("panorama", "video", "full_search", "short_search", "paper_panorama", "paper_video")
