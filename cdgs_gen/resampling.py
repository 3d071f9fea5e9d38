"""RePaint-style iterative resampling around a diffusers scheduler (paper Sec. 3.2, Algorithm 2).

:class:`ResamplingScheduler` wraps a scheduler whose ``set_timesteps`` has been called and gives the guided-search
loop everything it needs in one vocabulary of *levels*: level ``i`` (``0 <= i < T``) is the noise level of
``timesteps[i]``, and step ``i`` takes a sample from level ``i`` to the level it lands on (the clean level after the
last step). Noise levels are read from the scheduler object itself (``alphas_cumprod``, ``sigmas``,
``final_alpha_cumprod``), never re-derived from its config: CogVideoX shifts its SNR, Karras sigmas reshape theirs.

Every family is described by the variance-preserving (VP) noise level ``abar`` at each level and the factor that
takes a VP sample to the scheduler's own sample space (1 for VP schedulers, ``sqrt(1 + sigma^2)`` for the
variance-exploding Euler family, ``k = sqrt((1 - s)^2 + s^2)`` for rectified-flow samples ``x_s = (1 - s) x0 + s eps``,
whose VP form ``x_s / k`` has ``sqrt(abar) = (1 - s) / k``). From these, one formula serves all of them:

* ``renoise`` draws ``x_i ~ q(x_i | x_{i+1})`` in one closed-form draw, ``x_i = sqrt(r) x_{i+1} + sqrt(1 - r) z``
  with ``r = abar_i / abar_{i+1}`` in VP space (the exact forward kernel between the two levels, not a loop over
  betas). On flow samples it is the flow's exact kernel from ``s`` to a noisier ``s'``:
  ``x_s' = a x_s + b z`` with ``a = (1 - s') / (1 - s)``, ``b^2 = s'^2 - a^2 s^2``;
* ``predict_x0`` converts a model output (epsilon, v, sample or flow-velocity prediction) at a level into the
  Tweedie estimate of the clean sample (paper Eq. 2) and the noise it implies; a velocity ``v = eps - x0`` gives
  ``x0 = x_s - s v``.

The model's input is the scheduler's ``scale_model_input`` of the sample: the VP sample for the DDPM and Euler
families, the flow sample itself for flow matching (:func:`model_input_scale` is the factor from one to the other).

Multistep solvers keep history from earlier steps; a resampling jump makes that history belong to another
trajectory, so :meth:`ResamplingScheduler.reset_history` drops it and the next step is first order (DPM-Solver
multistep, UniPC, CogVideoXDPM). Second-order single-step schedulers are refused.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from diffusers import (
    CogVideoXDDIMScheduler,
    CogVideoXDPMScheduler,
    DDIMScheduler,
    DDPMScheduler,
    DPMSolverMultistepScheduler,
    EulerAncestralDiscreteScheduler,
    EulerDiscreteScheduler,
    FlowMatchEulerDiscreteScheduler,
    UniPCMultistepScheduler,
)
from diffusers.utils.torch_utils import randn_tensor

Generator = torch.Generator | list[torch.Generator] | None
ResampleSchedule = str | Callable[[int, int], int]
RESAMPLE_SCHEDULES = ("paper", "constant")
FLOW_PREDICTION = "flow_prediction"
PREDICTION_TYPES = ("epsilon", "v_prediction", "sample", FLOW_PREDICTION)


def flow_abar(sigma: torch.Tensor | float) -> torch.Tensor | float:
    """The VP level of flow level ``s``: ``x_s / k`` with ``k = sqrt((1 - s)^2 + s^2)`` has
    ``abar = (1 - s)^2 / k^2``."""
    return (1 - sigma) ** 2 / ((1 - sigma) ** 2 + sigma**2)


def flow_sigma(abar: float) -> float:
    """The flow level ``s`` of VP level ``abar`` (the inverse of :func:`flow_abar`):
    ``s / (1 - s) = sqrt((1 - abar) / abar)``."""
    a, b = math.sqrt(abar), math.sqrt(max(1.0 - abar, 0.0))
    return b / (a + b)


def model_input_scale(abar: float, prediction_type: str) -> float:
    """The factor from a VP sample at level ``abar`` to the model's input there: 1 for the VP and Euler families
    (their ``scale_model_input`` is the VP sample), ``k = 1 / (sqrt(abar) + sqrt(1 - abar))`` for a flow-matching
    model, which takes ``x_s = k x_vp`` (the only family that predicts ``flow_prediction``)."""
    if prediction_type != FLOW_PREDICTION:
        return 1.0
    return 1.0 / (math.sqrt(abar) + math.sqrt(max(1.0 - abar, 0.0)))


def _flow_levels(sigmas: torch.Tensor, num_steps: int):
    """Per-level tables of a rectified-flow schedule from its ``sigmas`` (``num_steps + 1`` values, the last the
    terminal level)."""
    s = sigmas.to(torch.float64)
    abar = flow_abar(s)
    scale = ((1 - s) ** 2 + s**2).sqrt()
    return abar[:num_steps], abar[1 : num_steps + 1], scale[:num_steps], scale[1 : num_steps + 1]


def resample_count(schedule: ResampleSchedule, step_index: int, num_steps: int, max_resample: int) -> int:
    """U(t): how many times step ``step_index`` (0-based, of ``num_steps``) is denoised.

    ``"paper"``: ``ceil((T - t + 1) / T * U_T)`` with ``t = T - step_index``, i.e.
    ``ceil((step_index + 1) / T * U_T)``,
    growing from about 1 at the noisiest step to ``U_T`` at the last. ``"constant"``: ``U_T`` at every step. A callable
    ``schedule(step_index, num_steps) -> int`` gives a custom count. Always at least 1 (1 = no resampling).
    """
    if schedule == "paper":
        u = math.ceil((step_index + 1) / num_steps * max_resample - 1e-9)
    elif schedule == "constant":
        u = max_resample
    elif callable(schedule):
        u = schedule(step_index, num_steps)
        if not isinstance(u, int) or isinstance(u, bool) or u < 1:
            raise ValueError(f"a custom resample schedule must return an int >= 1, got {u!r} at step {step_index}.")
    else:
        raise ValueError(f"`resample_schedule` must be one of {RESAMPLE_SCHEDULES} or a callable, got {schedule!r}.")
    return max(1, int(u))


class _Adapter:
    """One scheduler family: noise levels and how to take one step. Subclasses fill the per-level tables."""

    # whether the family's step reads ``eta`` (DDIM-style stochasticity); the others refuse eta > 0
    takes_eta = False
    # whether its samples are rectified-flow samples (the model predicts a velocity)
    flow = False

    def __init__(self, scheduler):
        self.scheduler = scheduler
        self.timesteps = scheduler.timesteps
        self.num_steps = len(self.timesteps)
        self.abar_at, self.abar_to, self.scale_at, self.scale_to = self._levels()

    # -- per-family -------------------------------------------------------------------------------------------
    def _levels(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def step(
        self, model_output: torch.Tensor, i: int, sample: torch.Tensor, generator: Generator, eta: float
    ) -> torch.Tensor:
        raise NotImplementedError

    def model_input(self, sample: torch.Tensor, i: int) -> torch.Tensor:
        return self.scheduler.scale_model_input(sample, self.timesteps[i])

    def reset_history(self) -> None:
        pass

    def remap(self, take) -> None:
        """Rebuilds per-candidate history rows with ``take(tensor) -> tensor`` (e.g. ``lambda t: t[index]``)."""


class _DiscreteVPAdapter(_Adapter):
    """DDIM, CogVideoXDDIM, CogVideoXDPM, DDPM: VP samples, ``alphas_cumprod`` indexed by integer timesteps."""

    takes_eta = True

    def _prev_timestep(self, t: int) -> int:
        s = self.scheduler
        return t - s.config.num_train_timesteps // s.num_inference_steps

    def _final_abar(self) -> torch.Tensor:
        return self.scheduler.final_alpha_cumprod

    def _levels(self):
        ac = self.scheduler.alphas_cumprod.to(torch.float64)
        at, to = [], []
        for t in self.timesteps.tolist():
            t = int(t)
            prev = self._prev_timestep(t)
            at.append(ac[t])
            to.append(ac[prev] if prev >= 0 else torch.as_tensor(self._final_abar(), dtype=torch.float64))
        ones = torch.ones(self.num_steps, dtype=torch.float64)
        return torch.stack(at), torch.stack(to), ones, ones.clone()

    def step(self, model_output, i, sample, generator, eta):
        return self.scheduler.step(
            model_output, self.timesteps[i], sample, eta=eta, generator=generator, return_dict=False
        )[0]


class _CogVideoXDDIMAdapter(_DiscreteVPAdapter):
    """CogVideoXDDIM's step takes ``eta`` but adds no noise: eta > 0 is refused rather than silently ignored."""

    takes_eta = False


class _DDPMAdapter(_DiscreteVPAdapter):
    takes_eta = False  # always the stochastic DDPM posterior

    def _prev_timestep(self, t: int) -> int:
        return int(self.scheduler.previous_timestep(t))

    def _final_abar(self) -> torch.Tensor:
        return self.scheduler.one

    def step(self, model_output, i, sample, generator, eta):
        return self.scheduler.step(model_output, self.timesteps[i], sample, generator=generator, return_dict=False)[0]


class _CogVideoXDPMAdapter(_DiscreteVPAdapter):
    """CogVideoXDPM keeps its history (the previous x0 estimate) outside the scheduler; it lives here."""

    def __init__(self, scheduler):
        super().__init__(scheduler)
        self.old_x0: torch.Tensor | None = None

    def step(self, model_output, i, sample, generator, eta):
        t_back = self.timesteps[i - 1] if i > 0 and self.old_x0 is not None else None
        prev, self.old_x0 = self.scheduler.step(
            model_output,
            self.old_x0,
            self.timesteps[i],
            t_back,
            sample,
            eta=eta,
            generator=generator,
            return_dict=False,
        )
        return prev

    def reset_history(self):
        self.old_x0 = None

    def remap(self, take):
        if self.old_x0 is not None:
            self.old_x0 = take(self.old_x0)


class _SigmaAdapter(_Adapter):
    """Euler, Euler-ancestral (variance exploding samples) and DPM-Solver multistep (VP samples): ``sigmas``."""

    variance_exploding = True

    def _levels(self):
        sig = self.scheduler.sigmas.to(torch.float64)
        abar = 1.0 / (1.0 + sig**2)
        scale = (1.0 + sig**2).sqrt() if self.variance_exploding else torch.ones_like(sig)
        n = self.num_steps
        return abar[:n], abar[1 : n + 1], scale[:n], scale[1 : n + 1]

    def _set_index(self, i: int) -> None:
        # The scheduler advances its own step index on every step; resampling steps the same level again.
        self.scheduler._step_index = i

    def model_input(self, sample, i):
        self._set_index(i)
        return self.scheduler.scale_model_input(sample, self.timesteps[i])

    def step(self, model_output, i, sample, generator, eta):
        self._set_index(i)
        return self.scheduler.step(model_output, self.timesteps[i], sample, generator=generator, return_dict=False)[0]


class _DPMSolverMultistepAdapter(_SigmaAdapter):
    variance_exploding = False

    def reset_history(self):
        s = self.scheduler
        s.model_outputs = [None] * s.config.solver_order
        s.lower_order_nums = 0

    def remap(self, take):
        s = self.scheduler
        s.model_outputs = [None if m is None else take(m) for m in s.model_outputs]


class _FlowMatchAdapter(_Adapter):
    """FlowMatchEuler (FLUX, SD3, Wan, LTX): rectified-flow samples at ``sigmas``; the model takes the sample as is
    (the scheduler has no ``scale_model_input``) and predicts the velocity ``eps - x0``."""

    flow = True

    def _levels(self):
        return _flow_levels(self.scheduler.sigmas, self.num_steps)

    def model_input(self, sample, i):
        return sample

    def step(self, model_output, i, sample, generator, eta):
        # the scheduler advances its own step index on every step; resampling steps the same level again
        self.scheduler._step_index = i
        return self.scheduler.step(model_output, self.timesteps[i], sample, generator=generator, return_dict=False)[0]


class _UniPCAdapter(_DPMSolverMultistepAdapter):
    """UniPC multistep (Wan's default): VP samples at ``sigmas``, or flow samples with ``use_flow_sigmas``. Its history
    is the predictor's past outputs and the corrector's last sample."""

    def __init__(self, scheduler):
        self.flow = bool(scheduler.config.use_flow_sigmas)
        super().__init__(scheduler)

    def _levels(self):
        if self.flow:
            return _flow_levels(self.scheduler.sigmas, self.num_steps)
        return super()._levels()

    def step(self, model_output, i, sample, generator, eta):
        self._set_index(i)  # deterministic: its step takes no generator
        return self.scheduler.step(model_output, self.timesteps[i], sample, return_dict=False)[0]

    def reset_history(self):
        super().reset_history()
        s = self.scheduler
        s.timestep_list = [None] * s.config.solver_order
        s.last_sample = None  # no corrector on the first step after a jump

    def remap(self, take):
        super().remap(take)
        s = self.scheduler
        if s.last_sample is not None:
            s.last_sample = take(s.last_sample)


# Order matters only for subclasses; the families are matched by isinstance.
SUPPORTED_SCHEDULERS: dict[type, type[_Adapter]] = {
    DDIMScheduler: _DiscreteVPAdapter,
    CogVideoXDDIMScheduler: _CogVideoXDDIMAdapter,
    CogVideoXDPMScheduler: _CogVideoXDPMAdapter,
    DDPMScheduler: _DDPMAdapter,
    EulerDiscreteScheduler: _SigmaAdapter,
    EulerAncestralDiscreteScheduler: _SigmaAdapter,
    DPMSolverMultistepScheduler: _DPMSolverMultistepAdapter,
    FlowMatchEulerDiscreteScheduler: _FlowMatchAdapter,
    UniPCMultistepScheduler: _UniPCAdapter,
}


# Short names for building a supported scheduler from any scheduler's config (``cdgs-gen --scheduler``), -> class.
SCHEDULER_CHOICES = {
    "ddim": "DDIMScheduler",
    "ddpm": "DDPMScheduler",
    "euler": "EulerDiscreteScheduler",
    "euler-ancestral": "EulerAncestralDiscreteScheduler",
    "dpm++": "DPMSolverMultistepScheduler",
    "cogvideox-ddim": "CogVideoXDDIMScheduler",
    "cogvideox-dpm": "CogVideoXDPMScheduler",
    "flow-euler": "FlowMatchEulerDiscreteScheduler",
    "unipc": "UniPCMultistepScheduler",
}


def supported_scheduler_names() -> list[str]:
    return [cls.__name__ for cls in SUPPORTED_SCHEDULERS]


def check_eta_supported(scheduler, eta: float) -> None:
    """Raises a ValueError if ``eta`` is not a number >= 0, or is > 0 on a scheduler whose step has no eta noise term
    (CogVideoXDDIM takes ``eta`` and ignores it; DDPM and Euler-ancestral are always stochastic; Euler and DPM++ are
    deterministic here). Stochastic eta-steps: DDIMScheduler and CogVideoXDPMScheduler."""
    if not isinstance(eta, (int, float)) or isinstance(eta, bool) or not (math.isfinite(eta) and eta >= 0):
        raise ValueError(f"`eta` must be a finite float >= 0, got {eta!r}.")
    check_scheduler_supported(scheduler)
    adapter = next(a for cls, a in SUPPORTED_SCHEDULERS.items() if isinstance(scheduler, cls))
    if eta > 0 and not adapter.takes_eta:
        takes = [cls.__name__ for cls, a in SUPPORTED_SCHEDULERS.items() if a.takes_eta]
        raise ValueError(
            f"`eta` {eta!r} has no effect with {type(scheduler).__name__} (its step has no eta noise term): pass "
            f"eta=0, or use a scheduler whose step takes eta: {', '.join(takes)}."
        )


def check_scheduler_supported(scheduler) -> None:
    """Raises a ValueError naming the supported schedulers if ``scheduler`` is not one of them."""
    if not any(isinstance(scheduler, cls) for cls in SUPPORTED_SCHEDULERS):
        raise ValueError(
            f"`scheduler` {type(scheduler).__name__} is not supported by CDGS resampling; supported: "
            f"{', '.join(supported_scheduler_names())}. Second-order single-step schedulers (Heun, DPM-Solver "
            "single-step, KDPM2) keep an intermediate sample a resampling jump cannot follow. "
            "Swap it with e.g. `pipe.scheduler = DDIMScheduler.from_config(pipe.scheduler.config)`."
        )
    if isinstance(scheduler, FlowMatchEulerDiscreteScheduler) and scheduler.config.invert_sigmas:
        raise ValueError(
            "FlowMatchEulerDiscreteScheduler with invert_sigmas=True (Mochi's reversed schedule) is not supported."
        )
    if isinstance(scheduler, UniPCMultistepScheduler):
        flow_sigmas = bool(scheduler.config.use_flow_sigmas)
        if flow_sigmas != (scheduler.config.prediction_type == FLOW_PREDICTION):
            raise ValueError(
                "UniPCMultistepScheduler needs use_flow_sigmas=True together with prediction_type='flow_prediction' "
                f"(a flow-matching model) or neither; got use_flow_sigmas={flow_sigmas} and prediction_type="
                f"{scheduler.config.prediction_type!r}."
            )
    if isinstance(scheduler, DPMSolverMultistepScheduler):
        if scheduler.config.algorithm_type not in ("dpmsolver++", "sde-dpmsolver++", "dpmsolver", "sde-dpmsolver"):
            raise ValueError(
                f"DPMSolverMultistepScheduler with algorithm_type={scheduler.config.algorithm_type!r} is not "
                "supported; use 'dpmsolver++' or 'sde-dpmsolver++'."
            )
        if getattr(scheduler.config, "use_flow_sigmas", False):
            raise ValueError("DPMSolverMultistepScheduler with use_flow_sigmas=True (flow matching) is not supported.")


class ResamplingScheduler:
    """A diffusers scheduler with the levels, forward kernel and Tweedie estimates CDGS needs.

    Args:
        scheduler: one of :data:`SUPPORTED_SCHEDULERS`, with ``set_timesteps`` already called.

    The sampling stochasticity ``eta`` is not a setting of the wrapper: it is :attr:`CDGSConfig.eta
    <cdgs_gen.CDGSConfig.eta>`, handed to every :meth:`step` by the search loop (one source of truth).

    Raises:
        ValueError: for an unsupported scheduler (the message lists the supported ones), an unknown
            ``prediction_type``, or a scheduler whose timesteps are not set.
    """

    def __init__(self, scheduler):
        check_scheduler_supported(scheduler)
        if getattr(scheduler, "timesteps", None) is None or getattr(scheduler, "num_inference_steps", None) is None:
            raise ValueError("call `scheduler.set_timesteps(num_inference_steps)` before wrapping it.")
        # flow matching's Euler has no prediction_type: its model always predicts the velocity
        self.prediction_type = getattr(scheduler.config, "prediction_type", None) or FLOW_PREDICTION
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(
                f"scheduler prediction_type {self.prediction_type!r} is not supported; use one of {PREDICTION_TYPES}."
            )
        self.scheduler = scheduler
        adapter_cls = next(a for cls, a in SUPPORTED_SCHEDULERS.items() if isinstance(scheduler, cls))
        self.adapter = adapter_cls(scheduler)
        if self.adapter.flow != (self.prediction_type == FLOW_PREDICTION):
            raise ValueError(
                f"prediction_type {self.prediction_type!r} does not match {type(scheduler).__name__}'s samples "
                f"({'flow' if self.adapter.flow else 'diffusion'}): 'flow_prediction' goes with flow samples only."
            )

    @property
    def timesteps(self) -> torch.Tensor:
        return self.adapter.timesteps

    @property
    def num_steps(self) -> int:
        return self.adapter.num_steps

    def level(self, i: int) -> int:
        """The sampling schedule's level of step ``i``: ``i`` itself (a :class:`~cdgs_gen.short_schedule.ShortSchedule`
        maps its steps onto this schedule's levels)."""
        return i

    @property
    def full(self) -> ResamplingScheduler:
        """The sampling schedule whose levels :meth:`level` names: this one (a short schedule spans another)."""
        return self

    @property
    def flow(self) -> bool:
        """Whether the samples are rectified-flow samples ``(1 - s) x0 + s eps`` (the model predicts a velocity)."""
        return self.adapter.flow

    def sigma(self, i: int) -> float:
        """The flow level ``s`` of level ``i`` (flow schedulers only; the timestep the model sees is ``s`` times the
        number of training timesteps)."""
        if not self.flow:
            raise ValueError(f"{type(self.scheduler).__name__} has no flow levels.")
        return flow_sigma(self.abar(i))

    @property
    def init_noise_scale(self) -> float:
        """The factor from unit Gaussian noise to a sample at the first level (``init_noise_sigma``; for flow samples,
        which the scheduler does not scale, ``k = sqrt((1 - s)^2 + s^2)`` of the first level: 1 when it starts at
        ``s = 1``, as FLUX, SD3 and Wan do)."""
        if self.flow:
            return float(self.adapter.scale_at[0])
        return float(getattr(self.scheduler, "init_noise_sigma", 1.0))

    def abar(self, i: int) -> float:
        """VP noise level ``abar`` (alpha-bar) at level ``i``."""
        return float(self.adapter.abar_at[i])

    def model_input(self, sample: torch.Tensor, i: int) -> torch.Tensor:
        """The scheduler's ``scale_model_input`` at level ``i``: the VP sample the model takes."""
        return self.adapter.model_input(sample, i)

    def check_eta(self, eta: float) -> None:
        """Refuses an ``eta`` the wrapped scheduler's step would not honour (instead of ignoring it silently)."""
        check_eta_supported(self.scheduler, eta)

    def step(
        self, model_output: torch.Tensor, i: int, sample: torch.Tensor, generator: Generator = None, eta: float = 0.0
    ):
        """One scheduler step from level ``i`` on the full latent (randomness only from ``generator``); ``eta`` is
        the DDIM-family stochasticity, read by DDIM and CogVideoXDPM (see :func:`check_eta_supported`)."""
        return self.adapter.step(model_output, i, sample, generator, eta)

    def renoise(self, sample: torch.Tensor, i: int, generator: Generator = None) -> torch.Tensor:
        """Draws ``x_i ~ q(x_i | x_{i+1})``: back from where step ``i`` landed to level ``i``, in one draw."""
        ad = self.adapter
        ratio = (ad.abar_at[i] / ad.abar_to[i]).clamp(max=1.0)
        vp = sample.double() / ad.scale_to[i]
        noise = randn_tensor(sample.shape, generator=generator, device=sample.device, dtype=sample.dtype)
        vp = ratio.sqrt() * vp + (1 - ratio).sqrt() * noise.double()
        return (vp * ad.scale_at[i]).to(sample.dtype)

    def add_noise(self, clean: torch.Tensor, level: int, generator: Generator = None) -> torch.Tensor:
        """Forward-noises ``clean`` to level ``level`` (``level == num_steps`` is the clean end: no noise).

        Used to inpaint anchors with matched noise (paper Algorithm 2, lines 5-6).
        """
        if level >= self.num_steps:
            abar, scale = float(self.adapter.abar_to[-1]), float(self.adapter.scale_to[-1])
        else:
            abar, scale = float(self.adapter.abar_at[level]), float(self.adapter.scale_at[level])
        noise = randn_tensor(clean.shape, generator=generator, device=clean.device, dtype=clean.dtype)
        return (math.sqrt(abar) * clean + math.sqrt(1 - abar) * noise) * scale

    def ancestral_step(
        self, model_output: torch.Tensor, i: int, sample: torch.Tensor, generator: Generator = None
    ) -> torch.Tensor:
        """One stochastic step from level ``i``: a draw from the DDPM posterior q(x_{i+1} | x_i, x0_hat) (DDIM with
        eta = 1), whatever the wrapped scheduler is. It keeps the marginals of the deterministic step, so it is used
        where copies of one candidate must diverge (after a prune refills the population) even when the sampler
        itself adds no noise (eta = 0, or the noise-free last steps).
        """
        ad = self.adapter
        abar_i, abar_n = float(ad.abar_at[i]), float(ad.abar_to[i])
        model_in = sample.double() / float(ad.scale_at[i]) * model_input_scale(abar_i, self.prediction_type)
        x0, eps = convert_model_output(model_output.double(), model_in, abar_i, self.prediction_type)
        var = 0.0 if abar_i >= 1 else (1 - abar_n) / (1 - abar_i) * max(0.0, 1 - abar_i / abar_n)
        noise = randn_tensor(sample.shape, generator=generator, device=sample.device, dtype=sample.dtype).double()
        vp_next = math.sqrt(abar_n) * x0 + math.sqrt(max(0.0, 1 - abar_n - var)) * eps + math.sqrt(var) * noise
        return (vp_next * float(ad.scale_to[i])).to(sample.dtype)

    def nearest_level(self, abar: float) -> tuple[float, torch.Tensor]:
        """The training timestep whose noise level is nearest to VP level ``abar``, as ``(its abar, timestep)``, the
        timestep in the dtype and device of the scheduler's timesteps (for model calls off the sampling grid). A
        flow-matching model is trained on continuous levels: there the level is ``abar`` itself, at timestep
        ``s * num_train_timesteps``."""
        if self.flow:
            value = flow_sigma(abar) * self.scheduler.config.num_train_timesteps
            return abar, torch.tensor(value, device=self.timesteps.device).to(self.timesteps.dtype)
        table = self.scheduler.alphas_cumprod.to(torch.float64)
        index = int((table - abar).abs().argmin())
        timestep = torch.tensor(index, device=self.timesteps.device).to(self.timesteps.dtype)
        return float(table[index]), timestep

    def reset_history(self) -> None:
        """Drops multistep history after a resampling jump (the next step is first order)."""
        self.adapter.reset_history()

    def remap(self, take) -> None:
        """Keeps per-candidate history aligned when the population is rebuilt: every history tensor becomes
        ``take(tensor)`` (the survivors' rows, indexed here or moved between processes by a parallel search)."""
        self.adapter.remap(take)

    def predict_x0(self, model_output: torch.Tensor, model_input: torch.Tensor, abar: float) -> torch.Tensor:
        """Tweedie estimate of the clean sample (paper Eq. 2) from a model output at VP level ``abar``."""
        return convert_model_output(model_output, model_input, abar, self.prediction_type)[0]


def model_output_from_x0(
    x0: torch.Tensor, model_input: torch.Tensor, abar: float, prediction_type: str
) -> torch.Tensor:
    """The model output (in ``prediction_type``) that implies the clean estimate ``x0`` at VP input ``model_input`` and
    level ``abar`` < 1: the inverse of :func:`convert_model_output` (eps = (x - sqrt(abar) x0) / sqrt(1 - abar);
    v = sqrt(abar) eps - sqrt(1 - abar) x0; a flow velocity at flow input x_s is (x_s - x0) / s)."""
    if not abar < 1:
        raise ValueError(f"`abar` must be below 1 (a noisy level) to express x0 as a model output, got {abar!r}.")
    if prediction_type == FLOW_PREDICTION:
        return (model_input - x0) / flow_sigma(abar)
    a, s = math.sqrt(abar), math.sqrt(1.0 - abar)
    eps = (model_input - a * x0) / s
    if prediction_type == "epsilon":
        return eps
    if prediction_type == "v_prediction":
        return a * eps - s * x0
    if prediction_type == "sample":
        return x0
    raise ValueError(f"`prediction_type` must be one of {PREDICTION_TYPES}, got {prediction_type!r}.")


def convert_model_output(
    model_output: torch.Tensor, model_input: torch.Tensor, abar: float, prediction_type: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(x0, eps) implied by a model output at VP level ``abar`` for the model's input ``x``: the VP sample
    ``sqrt(abar) x0 + sqrt(1-abar) eps``, or for ``flow_prediction`` the flow sample ``(1 - s) x0 + s eps`` at the flow
    level ``s`` of ``abar`` (:func:`flow_sigma`).

    Epsilon: x0 = (x - sqrt(1-abar) eps) / sqrt(abar). v: x0 = sqrt(abar) x - sqrt(1-abar) v,
    eps = sqrt(abar) v + sqrt(1-abar) x. Sample: eps = (x - sqrt(abar) x0) / sqrt(1-abar). Flow velocity
    v = eps - x0: x0 = x - s v, eps = x + (1 - s) v.
    """
    if prediction_type == FLOW_PREDICTION:
        sigma = flow_sigma(abar)
        return model_input - sigma * model_output, model_input + (1 - sigma) * model_output
    a, s = math.sqrt(abar), math.sqrt(max(1.0 - abar, 0.0))
    if prediction_type == "epsilon":
        return (model_input - s * model_output) / a, model_output
    if prediction_type == "v_prediction":
        return a * model_input - s * model_output, a * model_output + s * model_input
    if prediction_type == "sample":
        return model_output, (model_input - a * model_output) / s
    raise ValueError(f"`prediction_type` must be one of {PREDICTION_TYPES}, got {prediction_type!r}.")
