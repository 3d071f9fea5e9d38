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

from dataclasses import replace

import torch

from .compositor import WindowCompositor, WindowPredictor
from .config import CDGSConfig
from .overlap import parallel_generation
from .parallel import SearchGroup
from .population import (
    Anchors,
    Population,
    SearchHooks,
    SearchResult,
    default_progress,
)
from .resampling import (
    Generator,
    ResamplingScheduler,
)
from .sequential import sequential_generation

# the harmonisation pass's start in a default ``cdgs`` call that holds anchors (without: DEFAULT_HARMONIZE_FROM)
ANCHORED_HARMONIZE_FROM = 0.8


def guided_search(
    predict: WindowPredictor,
    latents: torch.Tensor,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    config: CDGSConfig,
    generator: Generator = None,
    anchors: Anchors | None = None,
    hooks: SearchHooks | None = None,
    score_predict: WindowPredictor | None = None,
    group: SearchGroup | None = None,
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
        hooks: the caller's hooks (:class:`~cdgs_gen.SearchHooks`: step and estimate callbacks, prune records,
            progress bar, interrupt, latent guidance, schedule starts); None for none.
        score_predict: the denoiser the curvature scores ask (prunes and the final ranking); default ``predict``.
            The pipelines pass one at a fixed guidance scale, so that under a dynamic CFG schedule every score of a
            call is measured in the same field.
        group: a :class:`~cdgs_gen.parallel.SearchGroup` to spread this one search over the processes of a
            torch.distributed group (candidate or window parallelism; every process makes the same call and gets
            the same result); None for one process.

    Returns:
        A :class:`SearchResult` with the best ``num_outputs`` per group first.
    """
    config.validated()
    scheduler.check_eta(config.eta)
    if hooks is not None and not isinstance(hooks, SearchHooks):
        raise ValueError(f"`hooks` must be a cdgs_gen.SearchHooks or None, got {type(hooks).__name__}.")
    hooks = hooks or SearchHooks()
    if config.method == "syncdiffusion" and hooks.guidance is None:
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
    hooks = replace(hooks, progress_bar=hooks.progress_bar or default_progress, score_predict=score_predict or predict)
    if group is not None and not isinstance(group, SearchGroup):
        raise ValueError(f"`group` must be a cdgs_gen.SearchGroup or None, got {type(group).__name__}.")
    sequential = config.effective_composition == "sequential"
    if anchors is not None and sequential and config.method == "cdgs" and config.harmonize_from is None:
        # with anchors the pass starts at 0.8, not 0.75: its windows on an anchor are guided (a second forward
        # each), the anchored figures were measured at 0.8, and 0.75 would put a photo at one end over 3x
        # multidiffusion at 28 steps (docs/cost.md, stop 51)
        config = replace(config, harmonize_from=ANCHORED_HARMONIZE_FROM)
    if anchors is not None and anchors.release is not None and sequential and config.effective_harmonize_from >= 1:
        raise ValueError(
            "anchors with a blend (`release`) are re-rendered by a parallel composition; the sequential "
            "composition without a harmonisation pass (harmonize_from=1) holds every anchored position: "
            "set harmonize_from below 1, or leave the blend out."
        )
    pop = Population(group, latents.shape[0])
    # one loop per composition: every window at every step, or the windows in sequence (then the harmonisation pass)
    generation = sequential_generation if sequential else parallel_generation
    if group is None:
        # a run of its own: fresh statistics, nothing written onto the caller's compositor
        return generation(predict, latents, scheduler, compositor.for_run(), config, generator, anchors, hooks, pop)
    group.check_population(latents.shape[0])
    group.phase, group.step, group.device = "setup", -1, latents.device
    group.check_same(latents, "latents")
    run = compositor.for_run(group, latents.shape[0] if group.mode == "candidates" else None)
    return generation(predict, latents, scheduler, run, config, generator, anchors, hooks, pop)
