"""A downsampled global window: the whole latent seen by the model at once, at high noise (faster propagation).

Composition passes information between windows only through their overlaps, about one window per model evaluation,
so at high noise distant windows decide their modes (styles, subjects) independently and the averaged walls between
their decisions are what makes long composed samples incoherent. A *global view* resizes the whole latent to one
window (average pooling along every windowed axis), asks the model once, and hands the low-frequency band of its
Tweedie estimate to every window (DemoFusion's global path, with pooling instead of dilation so that one model call
makes one decision for the whole latent).

Pooling f values averages their noise: for a VP sample ``x = sqrt(a) x0 + sqrt(1 - a) eps``,
``pool(x) = sqrt(a) pool(x0) + sqrt((1 - a) / f) eps'``. Rescaled by ``c = 1 / sqrt(a + (1 - a) / f)`` it is a VP
sample of the pooled content at the *lower* noise level ``a' = c^2 a``, which the model is asked at (the training
timestep whose ``alphas_cumprod`` is nearest to ``a'``; a flow-matching model is asked at ``a'`` itself, its input the
flow sample of that VP sample). The composed estimate then becomes::

    x0 = x0_local + w_i * (up(x0_global) - up(pool(x0_local)))

(the global view replaces the local estimate's coarsest band), with ``w_i`` decaying from ``global_view_weight`` to 0
over the first ``global_view_end`` of the schedule (half a cosine, as DemoFusion's scale), and is turned back into the
model's output type at level ``a``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .compositor import WindowCompositor, WindowPredictor, WindowRows
from .resampling import ResamplingScheduler, convert_model_output, model_input_scale, model_output_from_x0


def _resize_axes(x: torch.Tensor, compositor: WindowCompositor, to_window: bool) -> torch.Tensor:
    """Resizes every windowed axis of ``x``: down to the window by average pooling, or back up by linear
    interpolation."""
    for dim, plan in compositor.plans.items():
        if plan.length == plan.window:
            continue
        moved = x.movedim(dim, -1)
        shape = moved.shape
        flat = moved.reshape(-1, 1, shape[-1]).float()
        if to_window:
            size, resized = plan.window, F.adaptive_avg_pool1d(flat, plan.window)
        else:
            size, resized = plan.length, F.interpolate(flat, size=plan.length, mode="linear")
        x = resized.to(x.dtype).reshape(*shape[:-1], size).movedim(-1, dim)
    return x


def pool_to_window(x: torch.Tensor, compositor: WindowCompositor) -> torch.Tensor:
    """`(B, *S)` -> `(B, *window_shape)`: average pooling of every windowed axis down to the window size."""
    return _resize_axes(x, compositor, to_window=True)


def upsample_to_latent(x: torch.Tensor, compositor: WindowCompositor) -> torch.Tensor:
    """`(B, *window_shape)` -> `(B, *S)`: linear interpolation of every windowed axis back to the latent's length."""
    return _resize_axes(x, compositor, to_window=False)


def pooling_factor(compositor: WindowCompositor) -> float:
    """How many latent values one pooled value averages (the product over windowed axes of length / window)."""
    return math.prod(plan.length / plan.window for plan in compositor.plans.values())


def global_view_weight(step_index: int, num_steps: int, weight: float, end: float) -> float:
    """``weight * (1 + cos(pi * progress / end)) / 2`` while ``progress = step / T`` is below ``end``, else 0."""
    progress = step_index / num_steps
    if end <= 0 or progress >= end:
        return 0.0
    return weight * 0.5 * (1 + math.cos(math.pi * progress / end))


def apply_global_view(
    predict: WindowPredictor,
    composed: torch.Tensor,
    model_input: torch.Tensor,
    step_index: int,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    weight: float,
) -> torch.Tensor:
    """Blends the global view into a composed model output `(B, *S)` at level ``step_index`` (see module doc).

    One model row per candidate (counted in phase ``"global"``); the row's window start is the centre of each axis, so
    a per-window conditioning sees the middle of the latent.
    """
    abar = scheduler.abar(step_index)
    kind = scheduler.prediction_type
    f = pooling_factor(compositor)
    c = 1.0 / math.sqrt(abar + (1.0 - abar) / f)
    vp_input = model_input.double() / model_input_scale(abar, kind)
    pooled_vp = pool_to_window(vp_input, compositor) * c
    level, timestep = scheduler.nearest_level(c * c * abar)
    pooled = pooled_vp * model_input_scale(level, kind)
    batch = model_input.shape[0]
    starts = torch.tensor(
        [(plan.length - plan.window) // 2 for plan in compositor.plans.values()], device=model_input.device
    )
    rows = WindowRows(
        sample_index=torch.arange(batch, device=model_input.device),
        window_index=torch.full((batch,), -1, dtype=torch.long, device=model_input.device),
        starts=starts.expand(batch, -1),
    )
    out_global = compositor.evaluate(predict, pooled.to(model_input.dtype), timestep, rows, phase="global")
    x0_global = convert_model_output(out_global.double(), pooled, level, kind)[0]
    x0_local = convert_model_output(composed.double(), model_input.double(), abar, kind)[0]
    low_local = upsample_to_latent(pool_to_window(x0_local, compositor), compositor)
    x0 = x0_local + weight * (upsample_to_latent(x0_global, compositor) - low_local)
    return model_output_from_x0(x0, model_input.double(), abar, kind).to(composed.dtype)
