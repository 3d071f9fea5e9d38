"""What a search will cost before it runs: its window evaluations by phase, beside multidiffusion's on the same plan.

The count depends on the window plan, the schedule and the search settings, never on the model's weights or the
latent's values, so it is taken by the real search loop on a stand-in: every axis the plan does not window has size
one, the model is a free linear map, and the scheduler is a copy (the caller's is left as it was). That keeps one
definition of the price -- the loop's own counter -- instead of a formula that could drift from the loop.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from .anchors import Anchors
from .compositor import WindowCompositor
from .config import CDGSConfig
from .resampling import ResamplingScheduler


@dataclass(frozen=True)
class PlannedCost:
    """Window evaluations of one prompt's search (``by_phase``) and of multidiffusion (one candidate, no resampling)
    on the same plan and schedule."""

    by_phase: dict[str, int]
    multidiffusion: int
    at_most: int | None = None  # best-first rendering: when every candidate it may render is rendered

    @property
    def total(self) -> int:
        return sum(self.by_phase.values())

    @property
    def ratio(self) -> float:
        return self.total / max(1, self.multidiffusion)

    def describe(self, method: str) -> str:
        phases = ", ".join(f"{k} {v}" for k, v in self.by_phase.items())
        line = (
            f"{method}: {self.total} window evaluations planned per prompt ({phases}), {self.ratio:.2f}x "
            f"multidiffusion's {self.multidiffusion} on this window plan"
        )
        if self.at_most is not None and self.at_most > self.total:
            line += (
                f"; up to {self.at_most} ({self.at_most / max(1, self.multidiffusion):.2f}x) if the harmonisation "
                "pass flips the search's choice for every candidate it may render"
            )
        return line


def _stand_in_count(
    scheduler, compositor: WindowCompositor, config: CDGSConfig, shape, anchored: torch.Tensor | None = None
) -> dict[str, int]:
    from .search import guided_search  # the search imports this layer's modules; imported at call time

    latents = torch.zeros(config.population, *shape)
    run = compositor.for_run()
    result = guided_search(
        lambda windows, t, rows: 0.1 * windows,
        latents,
        ResamplingScheduler(copy.deepcopy(scheduler)),
        run,
        config,
        generator=torch.Generator().manual_seed(0),
        anchors=None if anchored is None else Anchors(anchored, torch.zeros(())),
        hooks=_quiet_hooks(),
    )
    return dict(result.stats.by_phase)


def _stand_in_anchors(anchors: Anchors | None, latent_shape, shape) -> torch.Tensor | None:
    """The anchors' mask on the stand-in's shape: a position is anchored where any of the positions it stands for
    is (an anchor spans the axes no window cuts: whole frames, every channel)."""
    if anchors is None:
        return None
    mask = anchors.mask.to("cpu", torch.bool).expand(1, *latent_shape)
    for d, n in enumerate(shape):
        if n == 1 and latent_shape[d] != 1:
            mask = mask.any(dim=d + 1, keepdim=True)
    return mask


def _quiet_hooks():
    from .population import SearchHooks

    return SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True))


def planned_cost(
    scheduler, compositor: WindowCompositor, config: CDGSConfig, latent_shape, anchors: Anchors | None = None
) -> PlannedCost:
    """The window evaluations ``config`` will spend per prompt on ``compositor``'s plan with ``scheduler`` (a diffusers
    scheduler whose timesteps are set; copied, not stepped) for latents of shape `(N, *latent_shape)`, and
    multidiffusion's on the same plan. ``anchors``: the call's (where they are changes the count: a window inside
    them is skipped, one that holds them may be guided)."""
    axes = set(compositor.plans)
    shape = [n if d + 1 in axes else 1 for d, n in enumerate(latent_shape)]
    anchored = _stand_in_anchors(anchors, latent_shape, shape)
    config = config.replace(num_outputs=min(config.num_outputs, config.population), return_history=False)
    if config.method == "syncdiffusion":  # multidiffusion's windows; its LPIPS gradient passes are not window rows
        config = config.replace(method="multidiffusion")
    at_most = None
    if config.renders_best_first:
        # the stand-in's scores say nothing about a real pass: count no re-render, and every re-render (factor 0)
        every = config.replace(harmonize_tolerance=0.0)
        at_most = sum(_stand_in_count(scheduler, compositor, every, shape, anchored).values())
        config = config.replace(harmonize_tolerance=math.inf)
    mine = _stand_in_count(scheduler, compositor, config, shape, anchored)
    md = CDGSConfig(method="multidiffusion", num_candidates=1, max_resample=1)
    return PlannedCost(mine, sum(_stand_in_count(scheduler, compositor, md, shape).values()), at_most)
