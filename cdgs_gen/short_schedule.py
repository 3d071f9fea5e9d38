"""A short schedule over some of a sampling schedule's levels: where the short search explores.

A window's layout and style are decided at high noise; the levels in between mostly refine detail. So the sequential
search can run its population on ``S`` of the ``T`` levels (``S = round(search_fraction x T)``, 0.3 in
:meth:`~cdgs_gen.config.CDGSConfig.short_search`) and one pass render the chosen candidate at every level afterwards
(the harmonisation pass, :func:`cdgs_gen.harmonization.harmonization_pass`): the search then costs ``S / T`` of the
search at the full schedule.

Every step of the short schedule is a DDIM step (Song et al. 2021, Eq. 12) between two levels of the sampling
schedule, written once in the variance-preserving (VP) form every family has (:mod:`cdgs_gen.resampling`):

    x_vp(j) = sqrt(abar_j) x0 + sqrt(1 - abar_j - var) eps + sqrt(var) z,
    var = eta^2 (1 - abar_j) / (1 - abar_i) (1 - abar_i / abar_j),

with ``(x0, eps)`` the Tweedie estimate and the noise the model output implies at level ``i``. On flow samples
(``x_s = (1 - s) x0 + s eps``) the eta = 0 step is exactly the flow's Euler step from ``s`` to ``s'``; on VP samples
it is DDIM itself. The model is asked at the sampling schedule's own timesteps, with the scheduler's own input scaling.
"""

from __future__ import annotations

import math

import torch
from diffusers.utils.torch_utils import randn_tensor

from .resampling import Generator, ResamplingScheduler, convert_model_output, model_input_scale


def short_levels(num_steps: int, num_levels: int) -> list[int]:
    """``num_levels`` levels of a ``num_steps``-step schedule, evenly spread from the noisiest (level 0), e.g.
    0, 5, ..., 45 of 50 for 10 levels, 0, 3, ..., 27 of 30."""
    if not 1 <= num_levels <= num_steps:
        raise ValueError(f"`num_levels` must be in [1, {num_steps}], got {num_levels!r}.")
    return sorted({round(j * num_steps / num_levels) for j in range(num_levels)})


class ShortSchedule:
    """The levels ``levels`` of ``scheduler`` as a schedule of their own, with the interface the sequential loop
    uses (:class:`~cdgs_gen.resampling.ResamplingScheduler`'s: ``num_steps``, ``timesteps``, ``model_input``,
    ``step``, ``renoise``, ``add_noise``, ``abar``). Level ``i`` here is level ``levels[i]`` of the full schedule
    (:meth:`level`); step ``i`` lands on level ``levels[i + 1]``, the last on the clean end."""

    def __init__(self, scheduler: ResamplingScheduler, levels: list[int]):
        n = scheduler.num_steps
        if not levels or levels[0] != 0 or any(b <= a for a, b in zip(levels, levels[1:])) or levels[-1] >= n:
            raise ValueError(f"`levels` must rise from 0 and stay below {n}, got {levels!r}.")
        self.full = scheduler
        self.levels = list(levels)
        self.prediction_type = scheduler.prediction_type
        self.flow = scheduler.flow
        self.timesteps = scheduler.timesteps[self.levels]

    @property
    def num_steps(self) -> int:
        return len(self.levels)

    @property
    def init_noise_scale(self) -> float:
        return self.full.init_noise_scale

    def level(self, i: int) -> int:
        """The full schedule's level of level ``i`` (``num_steps``: the clean end)."""
        return self.levels[i] if i < self.num_steps else self.full.num_steps

    def _tables(self, i: int) -> tuple[float, float]:
        """``(abar, scale)`` of level ``i`` (``num_steps``: the clean end)."""
        ad, level = self.full.adapter, self.level(i)
        if level >= self.full.num_steps:
            return float(ad.abar_to[-1]), float(ad.scale_to[-1])
        return float(ad.abar_at[level]), float(ad.scale_at[level])

    def abar(self, i: int) -> float:
        return self._tables(i)[0]

    def model_input(self, sample: torch.Tensor, i: int) -> torch.Tensor:
        return self.full.model_input(sample, self.level(i))

    def step(self, model_output, i: int, sample, generator: Generator = None, eta: float = 0.0) -> torch.Tensor:
        """The DDIM step from level ``i`` to level ``i + 1`` (the module docstring's formula)."""
        abar_i, scale_i = self._tables(i)
        abar_j, scale_j = self._tables(i + 1)
        model_in = sample.double() / scale_i * model_input_scale(abar_i, self.prediction_type)
        x0, eps = convert_model_output(model_output.double(), model_in, abar_i, self.prediction_type)
        var = 0.0
        if eta > 0 and abar_i < 1:
            var = eta**2 * (1 - abar_j) / (1 - abar_i) * max(0.0, 1 - abar_i / abar_j)
        vp = math.sqrt(abar_j) * x0 + math.sqrt(max(0.0, 1 - abar_j - var)) * eps
        if var > 0:
            vp = vp + math.sqrt(var) * randn_tensor(sample.shape, generator=generator, device=sample.device).double()
        return (vp * scale_j).to(sample.dtype)

    def renoise(self, sample: torch.Tensor, i: int, generator: Generator = None) -> torch.Tensor:
        """Draws ``x_i ~ q(x_i | x_{i+1})`` (the exact forward kernel between the two levels, in VP form)."""
        abar_i, scale_i = self._tables(i)
        abar_j, scale_j = self._tables(i + 1)
        ratio = min(1.0, abar_i / abar_j)
        noise = randn_tensor(sample.shape, generator=generator, device=sample.device, dtype=sample.dtype).double()
        vp = math.sqrt(ratio) * sample.double() / scale_j + math.sqrt(1 - ratio) * noise
        return (vp * scale_i).to(sample.dtype)

    def add_noise(self, clean: torch.Tensor, level: int, generator: Generator = None) -> torch.Tensor:
        return self.full.add_noise(clean, self.level(level), generator)

    def predict_x0(self, model_output, model_input, abar: float) -> torch.Tensor:
        return self.full.predict_x0(model_output, model_input, abar)

    def reset_history(self) -> None:
        """Nothing to drop: every step is single-step DDIM."""
