"""Split a latent into windows, run every window of every candidate through one callable, merge by weighted average.

The callable is the *window denoiser* contract of the whole package::

    predict(windows, t, rows) -> model_output

``windows`` is a batch of equal-size windows `(N, *window_shape)` of the *model input* (already scaled the way the
model expects), ``t`` the model timestep, and ``rows`` a :class:`WindowRows` that says which candidate and which
window each row is, so a caller can give windows their own conditioning (per-window prompts, position-specific
factors). Classifier-free guidance, if any, is the callable's business.

All windows x candidates go through the callable in as few calls as the ``max_batch`` budget allows; there is never
a Python loop per window. On a CUDA out-of-memory error the budget is halved and the call retried (said once).
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from .windows import BLEND_MODES, WindowPlan

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class WindowRows:
    """Identity of each row of a window batch.

    Attributes:
        sample_index: `(N,)` long, the row's candidate (index into the batch of full latents).
        window_index: `(N,)` long, the row's window, flattened over all planned axes (row-major in plan order).
        starts: `(N, num_axes)` long, the row's window start along each planned axis.
        probe: the call is not a step of these rows' schedule but a probe beside one (the forward difference of
            reconstruction guidance, at the level just evaluated): a model with state from call to call (diffusers'
            cache hooks) must compute it in full and leave the rows' state as the step left it.
    """

    sample_index: torch.LongTensor
    window_index: torch.LongTensor
    starts: torch.LongTensor
    probe: bool = False

    def __len__(self) -> int:
        return int(self.sample_index.shape[0])

    def select(self, rows: slice | torch.Tensor) -> WindowRows:
        return WindowRows(self.sample_index[rows], self.window_index[rows], self.starts[rows], self.probe)


WindowPredictor = Callable[[torch.Tensor, torch.Tensor, WindowRows], torch.Tensor]


@dataclass
class EvaluationStats:
    """Counts of model work: ``window_evals`` rows passed to the callable, ``model_calls`` calls made."""

    window_evals: int = 0
    model_calls: int = 0
    by_phase: dict[str, int] = field(default_factory=dict)

    def add(self, rows: int, calls: int, phase: str) -> None:
        self.window_evals += rows
        self.model_calls += calls
        self.by_phase[phase] = self.by_phase.get(phase, 0) + rows


def _is_out_of_memory(error: BaseException) -> bool:
    oom_type = getattr(torch, "OutOfMemoryError", None) or getattr(torch.cuda, "OutOfMemoryError", None)
    return (oom_type is not None and isinstance(error, oom_type)) or "out of memory" in str(error).lower()


class WindowCompositor:
    """Windows over one or more axes of a batch of latents `(B, *S)`.

    Args:
        plans: one :class:`WindowPlan` per windowed axis, keyed by the axis of the full latent (``>= 1``; axis 0 is
            the batch). Several axes give a grid of windows (their product).
        blend: ``"uniform"`` or ``"feathered"`` (see :mod:`cdgs_gen.windows`).
        max_batch: most rows per call of the callable; ``None`` sends everything at once (and halves on OOM).
        window_weights: optional per-axis `(num_windows, window)` positive weights that multiply the blend weights
            of that axis (with the default uniform blend: replace them), e.g. to trust a window less at one position
            (the long-video pipeline down-weights the first latent frame of windows that start mid-video), or a rule
            ``weights(plan) -> tensor`` that builds them for any plan of that axis (so shifted tilings get them too).
    """

    def __init__(
        self,
        plans: dict[int, WindowPlan],
        blend: str = "uniform",
        max_batch: int | None = None,
        window_weights: dict[int, torch.Tensor] | None = None,
    ):
        if not plans:
            raise ValueError("`plans` must name at least one axis, got an empty mapping.")
        for dim, plan in plans.items():
            if not isinstance(dim, int) or dim < 1:
                raise ValueError(f"windowed axes must be ints >= 1 (axis 0 is the batch), got {dim!r}.")
            if not isinstance(plan, WindowPlan):
                raise ValueError(f"`plans[{dim}]` must be a WindowPlan, got {type(plan).__name__}.")
        if blend not in BLEND_MODES:
            raise ValueError(f"`blend` must be one of {BLEND_MODES}, got {blend!r}.")
        if max_batch is not None and (not isinstance(max_batch, int) or max_batch < 1):
            raise ValueError(f"`max_batch` must be None or a positive int, got {max_batch!r}.")
        self.plans = dict(sorted(plans.items()))
        self.blend = blend
        self.window_weights: dict[int, torch.Tensor] = {}
        self.weight_rules: dict[int, Callable[[WindowPlan], torch.Tensor]] = {}
        for dim, weights in (window_weights or {}).items():
            plan = self.plans.get(dim)
            if plan is None:
                raise ValueError(f"`window_weights` names axis {dim}, which has no plan (axes: {list(self.plans)}).")
            if callable(weights):
                self.weight_rules[dim] = weights
                weights = weights(plan)
            weights = torch.as_tensor(weights, dtype=torch.float64)
            if weights.shape != (plan.num_windows, plan.window) or not (weights > 0).all():
                raise ValueError(
                    f"`window_weights[{dim}]` must be positive with shape ({plan.num_windows}, {plan.window}), got "
                    f"shape {tuple(weights.shape)}."
                )
            self.window_weights[dim] = weights
        self.max_batch = max_batch
        self.stats = EvaluationStats()
        self._warned_oom = False
        self._cache: dict = {}  # (kind, key, device, dtype) -> constant tensors reused on every step
        # set by a parallel search for its duration (cdgs_gen.parallel.SearchGroup): which rows this process evaluates
        self.share = None
        self.share_candidates: int | None = None

    def for_run(self, share=None, share_candidates: int | None = None) -> WindowCompositor:
        """This compositor for one search run: the same plans, weights and batching budget, its own statistics (a
        reused compositor does not report cumulative counts), its own batch halving after an out-of-memory error,
        and the run's process group; the caller's compositor is left as it was."""
        other = copy.copy(self)
        other.stats = EvaluationStats()
        other.share, other.share_candidates = share, share_candidates
        return other

    def with_blend(self, blend: str) -> WindowCompositor:
        """This compositor with other blend weights (sharing its statistics and batching budget); itself if equal."""
        if blend == self.blend:
            return self
        if blend not in BLEND_MODES:
            raise ValueError(f"`blend` must be one of {BLEND_MODES}, got {blend!r}.")
        weights = {**self.window_weights, **self.weight_rules}
        other = WindowCompositor(self.plans, blend=blend, max_batch=self.max_batch, window_weights=weights)
        other.stats = self.stats
        other.share, other.share_candidates = self.share, self.share_candidates
        return other

    def with_plan(self, dim: int, plan: WindowPlan) -> WindowCompositor:
        """A compositor with axis ``dim`` re-planned (e.g. a shifted tiling) that shares this one's statistics and
        batching budget. Per-axis weight rules are applied to the new plan; fixed weight tensors are dropped there."""
        plans = {**self.plans, dim: plan}
        weights = {d: rule for d, rule in self.weight_rules.items()}
        other = WindowCompositor(plans, blend=self.blend, max_batch=self.max_batch, window_weights=weights)
        other.stats = self.stats
        other.share, other.share_candidates = self.share, self.share_candidates
        return other

    @property
    def chain_axis(self) -> int:
        """The last planned axis: the chain along which candidates are spliced and windows are run in sequence."""
        return next(reversed(self.plans))

    @property
    def num_windows(self) -> int:
        n = 1
        for plan in self.plans.values():
            n *= plan.num_windows
        return n

    def window_shape(self, latent_shape: Sequence[int]) -> tuple[int, ...]:
        """Shape of one window (without batch) for a full latent of shape `(B, *S)`."""
        shape = list(latent_shape[1:])
        for dim, plan in self.plans.items():
            shape[dim - 1] = plan.window
        return tuple(shape)

    def _check(self, latents: torch.Tensor) -> None:
        for dim, plan in self.plans.items():
            if latents.ndim <= dim or latents.shape[dim] != plan.length:
                raise ValueError(
                    f"latents of shape {tuple(latents.shape)} do not match the plan for axis {dim} "
                    f"(length {plan.length})."
                )

    def _cached(self, key, build):
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def axis_weights(self, dim: int) -> torch.Tensor:
        """`(num_windows, window)` float64 merge weights of axis ``dim``."""
        plan = self.plans[dim]
        blend = plan.weights(self.blend).expand(plan.num_windows, -1)
        if dim in self.window_weights:
            return self.window_weights[dim] * blend
        return blend

    def rows(self, batch_size: int, device: torch.device | str = "cpu") -> WindowRows:
        """Row identities for ``batch_size`` candidates, in the order :meth:`split` emits rows."""
        return self._cached(("rows", batch_size, str(device)), lambda: self._build_rows(batch_size, device))

    def _build_rows(self, batch_size: int, device) -> WindowRows:
        counts = [p.num_windows for p in self.plans.values()]
        grids = torch.meshgrid(*[torch.arange(c) for c in counts], indexing="ij")
        starts = torch.stack(
            [torch.tensor(p.starts)[g.reshape(-1)] for p, g in zip(self.plans.values(), grids)], dim=-1
        )
        m = self.num_windows
        return WindowRows(
            sample_index=torch.arange(batch_size).repeat_interleave(m).to(device),
            window_index=torch.arange(m).repeat(batch_size).to(device),
            starts=starts.repeat(batch_size, 1).to(device),
        )

    def split(self, latents: torch.Tensor) -> torch.Tensor:
        """`(B, *S)` -> `(B * num_windows, *window_shape)`; rows ordered candidate-major, then window."""
        self._check(latents)
        batch = latents.shape[0]
        x = latents.unsqueeze(1)  # (B, 1, *S): axis 1 collects window indices, data axes shift by one
        for dim, plan in self.plans.items():
            idx = self._cached(("index", dim, str(latents.device)), lambda p=plan: p.index.to(latents.device))
            moved = x.movedim(dim + 1, -1)  # (B, M_prev, ..., L)
            win = moved[..., idx]  # (B, M_prev, ..., M, W)
            win = win.movedim(-2, 2)  # (B, M_prev, M, ..., W)
            win = win.reshape(batch, -1, *win.shape[3:])  # (B, M_prev*M, ..., W)
            x = win.movedim(-1, dim + 1)
        return x.reshape(batch * x.shape[1], *x.shape[2:])

    def merge(self, window_values: torch.Tensor, batch_size: int) -> torch.Tensor:
        """Inverse of :meth:`split` by weighted average: `(B * num_windows, *window_shape)` -> `(B, *S)`.

        Accumulates in float32 (float64 for float64 input) and returns the input dtype.
        """
        out_dtype = window_values.dtype
        acc_dtype = torch.float64 if out_dtype == torch.float64 else torch.float32
        x = window_values.to(acc_dtype).reshape(batch_size, -1, *window_values.shape[1:])
        counts = [p.num_windows for p in self.plans.values()]
        # undo the axes in reverse order of split; the windows of the last-split axis are the fastest index
        for k, (dim, plan) in reversed(list(enumerate(self.plans.items()))):
            m_prev = 1
            for c in counts[:k]:
                m_prev *= c
            dev = x.device
            w, flat_index, coverage = self._cached(
                ("merge", dim, str(dev), acc_dtype), lambda d=dim: self._merge_consts(d, dev, acc_dtype)
            )
            y = x.reshape(batch_size, m_prev, plan.num_windows, *x.shape[2:]).movedim(dim + 2, -1)
            w = w.reshape(plan.num_windows, *([1] * (y.ndim - 4)), plan.window)  # (M, 1, ..., W)
            y = (y * w).movedim(2, -2)  # (B, M_prev, ..., M, W)
            flat = y.reshape(*y.shape[:-2], -1)
            summed = torch.zeros(*flat.shape[:-1], plan.length, dtype=acc_dtype, device=x.device)
            summed.index_add_(-1, flat_index, flat)
            summed = summed / coverage
            x = summed.movedim(-1, dim + 1)  # (B, M_prev, *S with this axis restored)
        return x.reshape(batch_size, *x.shape[2:]).to(out_dtype)

    def _merge_consts(self, dim: int, device, dtype):
        plan = self.plans[dim]
        weights = self.axis_weights(dim)
        flat_index = plan.index.reshape(-1)
        coverage = torch.zeros(plan.length, dtype=torch.float64).index_add_(0, flat_index, weights.reshape(-1))
        return weights.to(device=device, dtype=dtype), flat_index.to(device), coverage.to(device=device, dtype=dtype)

    def evaluate(
        self, predict: WindowPredictor, windows: torch.Tensor, t: torch.Tensor, rows: WindowRows, phase: str = "sample"
    ) -> torch.Tensor:
        """Runs ``predict`` over all rows in chunks of at most ``max_batch`` rows; halves the chunk on OOM.

        In a parallel search (``self.share`` set) this process evaluates only its rows (its candidates', or its
        share of the rows) and the others are filled in as the mode says (:meth:`SearchGroup.complete`)."""
        share = self.share
        if share is None:
            return self._evaluate(predict, windows, t, rows, phase)
        n = windows.shape[0]
        mine = share.rows_to_evaluate(rows.sample_index, self.share_candidates)
        local = self._evaluate(predict, windows[mine], t, rows.select(mine), phase)
        return share.complete(local, mine, n, what=f"gathering {phase} window outputs")

    def _evaluate(self, predict, windows, t, rows, phase):
        n = windows.shape[0]
        if n == 0:  # a parallel process with no row in this call
            self.stats.add(0, 0, phase)
            return windows.new_zeros(0, *windows.shape[1:])
        while True:
            chunk = n if self.max_batch is None else min(self.max_batch, n)
            try:
                outs = [
                    predict(windows[s : s + chunk], t, rows.select(slice(s, s + chunk))) for s in range(0, n, chunk)
                ]
            except RuntimeError as error:
                if not _is_out_of_memory(error) or chunk <= 1:
                    raise
                self.max_batch = max(1, chunk // 2)
                if torch.cuda.is_available():
                    torch.cuda.empty_cache()
                if not self._warned_oom:
                    logger.warning(
                        "Out of memory with %d windows per model call; retrying with %d (and halving again if "
                        "needed). Pass a smaller `max_batch` to skip the retries.",
                        chunk,
                        self.max_batch,
                    )
                    self._warned_oom = True
                continue
            self.stats.add(n, len(outs), phase)
            return outs[0] if len(outs) == 1 else torch.cat(outs, dim=0)

    def compose(
        self, predict: WindowPredictor, latents: torch.Tensor, t: torch.Tensor, phase: str = "sample"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`__call__`, and also returns the per-window outputs `(B * num_windows, *window_shape)` (the
        free overlap-disagreement score reads them)."""
        rows = self.rows(latents.shape[0], latents.device)
        out = self.evaluate(predict, self.split(latents), t, rows, phase=phase)
        return self.merge(out, latents.shape[0]), out

    def __call__(self, predict: WindowPredictor, latents: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Composed model output for full latents `(B, *S)`: split, evaluate, merge (paper Eq. 3)."""
        return self.compose(predict, latents, t)[0]
