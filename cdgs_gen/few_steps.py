"""The default's score on the schedule a call runs: one model call per score from 4 steps up (stop 52), and below 24
steps (FLUX.1 schnell's and FLUX.2 [klein]'s 4 steps, Z-Image-Turbo's 9) the rest of the short schedule's default
(stop 51).

Every finished window is scored with ONE model call, the noise estimate on the clean window itself: the first leg of
Eq. 4's inversion path from the clean end, where the noise is zero (``inversion_steps=1``,
:func:`cdgs_gen.pruning.inversion_curvature`). A window that sits between the modes of the window distribution is
not where the model expects a clean sample, so its estimate there is large. Below 24 steps the curvature's P = 4
inversions and the pass's re-score were a fixed price per window that multidiffusion's T evaluations per window do
not pay (7.96x at 4 steps, 4.98x at 9; docs/cost.md "Stop 51"); from 24 steps the three-level curvature cost
2.56-2.85x and the one level costs 2.34-2.51x at every family, every world row within one seed in twenty and the
trained video UNet's one style 0.95 -> 1.00 at every length; what it gives up is a trained UNet panorama seed set's
pooled seam, 1.089 -> 1.146 against the bound 1.112 (docs/cost.md "Stop 52"). At every length of schedule the
winner alone is rendered, not re-scored (``harmonize_tolerance=None``: the jump tolerance was set for the curvature).
The rest of the short schedule's default, below 24 steps:

* the pass renders the winner on the fixed four-fold grid (``moving_windows=False``): at 4 steps the moving grid's
  sixteen-fold last evaluation alone costs 1.75x multidiffusion;
* K = 2 elites; where the pass is one step (T <= 5 at 0.75: 4 steps) a population of 3 instead of 4 and the pass at
  U = 1 (``harmonize_resample=1``), which keeps the call within 3x multidiffusion (4 candidates: 3.46x at 4 steps,
  U = 2: 3.18x); with two pass steps or more (9 steps) 4 candidates and U = 2.

Below 4 steps the default is as it was (not even 3 candidates fit 3x there). The regime belongs to
``inversion_steps="auto"``: a call that sets ``inversion_steps`` runs its config as given (``3`` from 24 steps and
``4`` below are stop 51's default's), and each other change is made only where the caller left that field at its
default.
"""

from __future__ import annotations

from .config import CDGSConfig

FEW_STEPS = 24  # below, the short schedule's grid, population and pass (the curvature would need 4 levels there)
FEWEST_STEPS = 4  # below, 3 candidates do not fit 3x (about 3.6x at 3 steps); 1-2 steps: CDGSConfig.at_few_steps
ONE_STEP_PASS_POPULATION = 3


def at_steps(config: CDGSConfig, num_steps: int) -> CDGSConfig:
    """``config`` as the default runs it on a ``num_steps`` schedule: unchanged below 4 steps, for a method other
    than the sequential ``cdgs`` with a pass, and when the caller set ``inversion_steps``; from 24 steps on only the
    score (one level) and the tolerance (none) change."""
    if num_steps < FEWEST_STEPS or config.method != "cdgs":
        return config
    if config.effective_composition != "sequential":
        return config
    if config.inversion_steps != "auto":  # the caller chose the score: the config as given
        return config
    pass_level = config.harmonize_level(num_steps)
    if pass_level is None:
        return config
    default = CDGSConfig()
    changes: dict = {"inversion_steps": 1}
    if config.harmonize_tolerance == default.harmonize_tolerance:
        changes["harmonize_tolerance"] = None
    if num_steps >= FEW_STEPS:  # a long schedule: its grid, population and pass as they are (stop 52)
        return config.replace(**changes)
    one_step_pass = num_steps - pass_level == 1
    if config.harmonize_resample == default.harmonize_resample and config.moving_windows is None:
        changes.update(harmonize_resample=1 if one_step_pass else default.harmonize_resample, moving_windows=False)
    population = ONE_STEP_PASS_POPULATION if one_step_pass else default.population
    if config.num_candidates is None and config.elite_fraction == default.elite_fraction:
        if config.num_outputs <= population:  # K = 2 of 3 or of 4
            changes.update(num_candidates=population, elite_fraction=0.5)
    return config.replace(**changes)
