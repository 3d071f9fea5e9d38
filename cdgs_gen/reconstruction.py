"""Reconstruction guidance (Ho et al. 2022, "Video Diffusion Models", Sec. 3.1): a window whose held positions are
known is evaluated so that its new positions follow the gradient of the held part's reconstruction error, instead of
seeing the held values only through their noised copies (replacement). The sequential search guides the windows
``held_positions`` names; the harmonisation pass guides the windows that hold a user's anchor (:func:`guided_compose`).
"""

from __future__ import annotations

import math

import torch

from .anchors import Anchors
from .compositor import WindowCompositor, WindowPredictor, WindowRows
from .resampling import ResamplingScheduler, model_input_scale, model_output_from_x0


def guided_model_output(
    predict: WindowPredictor,
    model_in: torch.Tensor,
    i: int,
    t: torch.Tensor,
    rows: WindowRows,
    held: Anchors,
    scheduler: ResamplingScheduler,
    compositor: WindowCompositor,
    weight: float,
) -> torch.Tensor:
    """The model output at level ``i`` for windows with model input ``model_in`` whose ``held`` positions are known,
    with reconstruction guidance on the other positions: x0_b <- x0_b - (w_r sqrt(abar) / 2) grad_{x_b}
    ||x_a - x0_a(x)||^2, the gradient taken through the model at the VP input; returned as the model output that
    implies the guided x0, so any scheduler step takes it. Held positions keep the model's own estimate (the loop
    replaces them by their noised values anyway). In a parallel search every process evaluates these rows itself:
    the gradient of a row needs that row's own forward pass."""
    abar = scheduler.abar(i)
    mask = held.mask.to(model_in.device)
    evaluate = compositor.evaluate if compositor.share is None else compositor._evaluate
    if not bool(mask.any()):  # nothing held (the first window): the plain model output
        return evaluate(predict, model_in, t, rows)
    with torch.enable_grad():
        model_in = model_in.detach().requires_grad_(True)
        out = evaluate(predict, model_in, t, rows)
        x0 = scheduler.predict_x0(out, model_in, abar)
        error = (x0 - held.values.to(x0)).masked_fill(~mask, 0.0).pow(2).sum()
        (grad,) = torch.autograd.grad(error, model_in)
    # a backward pass costs about two forward ones: counted so that cost comparisons stay honest
    compositor.stats.add(2 * len(rows), 0, "guidance")
    x0 = x0.detach()
    if abar <= 0 or abar >= 1:  # zero SNR: no gradient signal (sqrt(abar) = 0); clean: nothing to guide
        return out.detach()
    # the formula's gradient is taken at the VP input; a flow model's input is k times it (d/dx_vp = k d/dx_s)
    grad = grad * model_input_scale(abar, scheduler.prediction_type)
    guided = torch.where(mask, x0, x0 - weight * math.sqrt(abar) / 2 * grad)
    return model_output_from_x0(guided, model_in.detach(), abar, scheduler.prediction_type).to(out.dtype)


def guided_compose(
    compositor: WindowCompositor,
    predict: WindowPredictor,
    model_in: torch.Tensor,
    t: torch.Tensor,
    i: int,
    held: Anchors,
    scheduler: ResamplingScheduler,
    weight: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``compositor.compose`` (split, evaluate, merge: Eq. 3) with the windows that hold a ``held`` position and a
    free one guided by reconstruction (:func:`guided_model_output`) and the others evaluated as they are (guidance
    would change nothing in a window held throughout). Returns the composed output and the per-window outputs."""
    batch = model_in.shape[0]
    rows = compositor.rows(batch, model_in.device)
    windows = compositor.split(model_in)
    mask = compositor.split(held.mask.to(model_in.device).expand(batch, *model_in.shape[1:]))
    values = compositor.split(held.values.to(model_in).expand(batch, *model_in.shape[1:]))
    guided = mask.flatten(1).any(dim=1) & ~mask.flatten(1).all(dim=1)
    out = torch.empty_like(windows)
    plain = torch.nonzero(~guided).flatten()
    if plain.numel():
        out[plain] = compositor.evaluate(predict, windows[plain], t, rows.select(plain))
    some = torch.nonzero(guided).flatten()
    if some.numel():
        anchors = Anchors(mask[some], values[some])
        rows_g = rows.select(some)
        out[some] = guided_model_output(predict, windows[some], i, t, rows_g, anchors, scheduler, compositor, weight)
    return compositor.merge(out, batch), out
