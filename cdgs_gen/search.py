"""The guided search's entry (:func:`guided_search`): its checks, then the loop of the config's composition, the
parallel one (:mod:`cdgs_gen.overlap`, paper Algorithms 1 and 2) or the sequential one (:mod:`cdgs_gen.sequential`).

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
from collections.abc import Callable

import torch

from .compositor import WindowCompositor, WindowPredictor
from .config import CDGSConfig
from .overlap import parallel_generation
from .parallel import SearchGroup
from .population import (
    Anchors,
    EstimateCallback,
    LatentGuidance,
    Population,
    ScheduleStartCallback,
    SearchHooks,
    SearchResult,
    StepCallback,
    StepRecord,
    default_progress,
)
from .resampling import (
    Generator,
    ResamplingScheduler,
)
from .sequential import sequential_generation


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
            ``init_noise_sigma``); G prompt groups of B = ``config.population`` candidates each, group-major.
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
    if config.method == "syncdiffusion" and guidance is None:
        raise ValueError(
            "`method='syncdiffusion'` steers every step by the `guidance` hook (its LPIPS gradient on decoded "
            "windows); "
            "pass one, or run it through CDGSPanoramaPipeline, which does."
        )
    b = config.population
    if latents.shape[0] % b:
        raise ValueError(
            f"`latents` batch {latents.shape[0]} is not a multiple of num_candidates={b} (groups of B candidates)."
        )
    if isinstance(generator, list) and len(generator) not in (1, latents.shape[0]):
        raise ValueError(
            f"`generator` is a list of {len(generator)}; pass one generator or one per candidate row "
            f"({latents.shape[0]})."
        )
    hooks = SearchHooks(
        step_callback,
        progress_bar or default_progress,
        guidance,
        interrupt,
        score_predict or predict,
        estimate_callback,
        prune_callback,
        schedule_start_callback,
    )
    if group is not None and not isinstance(group, SearchGroup):
        raise ValueError(f"`group` must be a cdgs_gen.SearchGroup or None, got {type(group).__name__}.")
    pop = Population(group, latents.shape[0])
    # one loop per composition: every window at every step, or the windows in sequence (then the harmonisation pass)
    generation = sequential_generation if config.effective_composition == "sequential" else parallel_generation
    if group is None:
        return generation(predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop)
    group.check_population(latents.shape[0])
    group.phase, group.step, group.device = "setup", -1, latents.device
    group.check_same(latents, "latents")
    compositor.share = group
    compositor.share_candidates = latents.shape[0] if group.mode == "candidates" else None
    try:
        return generation(predict, latents, scheduler, compositor, config, generator, anchors, hooks, pop)
    finally:
        compositor.share, compositor.share_candidates = None, None
