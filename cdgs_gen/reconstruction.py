"""Reconstruction guidance (Ho et al. 2022, "Video Diffusion Models", Sec. 3.1): a window whose held positions are
known is evaluated so that its new positions follow the gradient of the held part's reconstruction error, instead of
seeing the held values only through their noised copies (replacement). The sequential search guides the windows
``held_positions`` names; the harmonisation pass guides the windows that hold a user's anchor (:func:`guided_compose`).
The gradient is read from one more forward pass (a denoiser's Jacobian is symmetric) or, on request, by autograd.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from .anchors import Anchors
from .compositor import WindowCompositor, WindowPredictor, WindowRows
from .config import CDGSConfig
from .resampling import ResamplingScheduler, model_input_scale, model_output_from_x0

# ``reconstruction_schedule="rising"``: the weight rises at most to this multiple of w_r
RISING_CAP = 4.0


def rising_weight(held: Anchors, weight: float, abar: float) -> torch.Tensor:
    """`(N, 1, ...)` each row's reconstruction weight under the ``"rising"`` schedule (the default):
    1 + (1 - abar) / (abar v), held between w_r (``weight``) and RISING_CAP w_r, with v the mean square of the row's
    held values (the anchor's own scale); no model call.

    Why: guidance moves x0_b by w sqrt(abar) J_ba r (r = x0_a - x_a the held part's residual), where exact
    conditioning on a Gaussian moves it by J_ba J_aa^{-1} r. For a direction of data variance v the exact score's
    J_aa is sqrt(abar) v / (abar v + 1 - abar), so the weight that conditions exactly is 1 + (1 - abar) / (abar v):
    large at high noise, where a constant w_r under-conditions and the new positions' early layout meets the anchor
    with a step, and falling to 1 at low noise. w_r stays the floor there: a composed estimate averages a guided
    window with windows that do not hold the anchor, which dilute it (w_r = 4 reaches the conditional law on the
    Gaussian chain, 1 half of it: tests/core/test_anchored_guidance.py). The anchor's mean square stands in for v:
    a diffusers VAE scales its latents to about unit variance, where the weight exceeds w_r = 4 only below abar =
    0.25; the synthetic worlds' anchors have 0.1-0.6, where it rises from abar 0.35-0.77 (docs/seams.md, "A rising
    weight")."""
    mask = held.mask
    dims = tuple(range(1, mask.ndim))
    values = torch.where(mask, held.values.double(), 0.0)
    v = values.pow(2).sum(dims, keepdim=True) / mask.sum(dims, keepdim=True).clamp(min=1)
    exact = 1 + (1 - abar) / (abar * v.clamp(min=1e-12))
    return exact.clamp(min=weight, max=RISING_CAP * weight)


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
    gradient: str = "finite_difference",
    schedule: str = "constant",
) -> torch.Tensor:
    """The model output at level ``i`` for windows with model input ``model_in`` whose ``held`` positions are known,
    with reconstruction guidance on the other positions: x0_b <- x0_b - (w_r sqrt(abar) / 2) grad_{x_b}
    ||x_a - x0_a(x)||^2, the gradient taken at the VP input; returned as the model output that implies the guided
    x0, so any scheduler step takes it. Held positions keep the model's own estimate (the loop replaces them by
    their noised values anyway). In a parallel search every process evaluates these rows itself: the gradient of a
    row needs that row's own evaluation.

    ``gradient``: ``"finite_difference"`` -- the gradient is 2 J^T r for the held residual r and J = d x0 / dx, and a
    denoiser's J is symmetric (J = (I + (1 - abar) H) / sqrt(abar) for the exact score, H a Hessian), so J^T r = J r
    is read from one more forward pass at x + h r: one evaluation per row, no autograd, no activations kept.
    ``"backward"`` -- autograd through the model (a backward pass, counted as two evaluations per row): exact for
    a network whose Jacobian is not symmetric, and it keeps the forward pass's activations for the backward one
    (the pipelines bound them by diffusers' gradient checkpointing for the call).

    ``schedule``: ``"constant"`` -- w_r = ``weight`` at every level and row; ``"rising"`` -- each row's weight
    from the noise level and its anchor's scale (:func:`rising_weight`), ``weight`` its floor."""
    abar = scheduler.abar(i)
    mask = held.mask.to(model_in.device)
    evaluate = compositor.evaluate if compositor.share is None else compositor._evaluate
    if not bool(mask.any()) or abar <= 0 or abar >= 1:
        # nothing held (the first window), zero SNR (sqrt(abar) = 0: no signal) or clean: the plain model output
        return evaluate(predict, model_in, t, rows)
    if gradient == "backward":
        with torch.enable_grad():
            model_in = model_in.detach().requires_grad_(True)
            out = evaluate(predict, model_in, t, rows)
            x0 = scheduler.predict_x0(out, model_in, abar)
            error = (x0 - held.values.to(x0)).masked_fill(~mask, 0.0).pow(2).sum()
            (grad,) = torch.autograd.grad(error, model_in)
        # a backward pass costs about two forward ones: counted so that cost comparisons stay honest
        compositor.stats.add(2 * len(rows), 0, "guidance")
        out, x0, model_in = out.detach(), x0.detach(), model_in.detach()
    else:
        out = evaluate(predict, model_in, t, rows)
        x0 = scheduler.predict_x0(out, model_in, abar)
        grad = 2 * _symmetric_jacobian_product(
            predict, model_in, x0, out.dtype, abar, held, t, rows, scheduler, evaluate
        )
    # the formula's gradient is taken at the VP input; a flow model's input is k times it (d/dx_vp = k d/dx_s)
    grad = grad * model_input_scale(abar, scheduler.prediction_type)
    if schedule == "rising":
        weight = rising_weight(held, weight, abar).to(x0)
    guided = torch.where(mask, x0, x0 - weight * math.sqrt(abar) / 2 * grad)
    return model_output_from_x0(guided, model_in, abar, scheduler.prediction_type).to(out.dtype)


def _symmetric_jacobian_product(predict, model_in, x0, precision, abar, held, t, rows, scheduler, evaluate):
    """J r for the held residual r = mask (x0 - x_a) and J = d x0 / d model_in, by a forward difference along r
    (counted under ``"guidance"``, one evaluation per row). The step h moves each row's input by sqrt(eps) of its own
    size, eps that of the model output's dtype (``precision``: a bf16 model's output carries 3 digits whatever the
    latents' dtype): the usual balance of truncation against rounding error."""
    mask = held.mask.to(model_in.device)
    residual = (x0 - held.values.to(x0)).masked_fill(~mask, 0.0)
    dims = tuple(range(1, model_in.ndim))
    size = model_in.double().pow(2).mean(dims, keepdim=True).sqrt().clamp(min=1e-3)
    norm = residual.double().pow(2).mean(dims, keepdim=True).sqrt()
    h = torch.finfo(precision).eps ** 0.5 * size / norm.clamp(min=1e-30)
    moved_in = (model_in.double() + h * residual.double()).to(model_in.dtype)
    probe = dataclasses.replace(rows, probe=True)  # a cache hook would reuse the step's own output for it
    moved_x0 = scheduler.predict_x0(evaluate(predict, moved_in, t, probe, "guidance"), moved_in, abar)
    # the step as the input took it (rounded to its dtype); a row whose held part is reconstructed exactly: no gradient
    taken = ((moved_in.double() - model_in.double()) * residual.double()).sum(dims, keepdim=True) / (
        residual.double().pow(2).sum(dims, keepdim=True).clamp(min=1e-300)
    )
    product = (moved_x0.double() - x0.double()) / taken.clamp(min=1e-300)
    return torch.where(norm > 0, product, torch.zeros_like(product)).to(x0.dtype)


def guided_compose(
    compositor: WindowCompositor,
    predict: WindowPredictor,
    model_in: torch.Tensor,
    t: torch.Tensor,
    i: int,
    held: Anchors,
    scheduler: ResamplingScheduler,
    config: CDGSConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``compositor.compose`` (split, evaluate, merge: Eq. 3) with the windows that hold a ``held`` position and a
    free one guided by reconstruction (:func:`guided_model_output`, at the ``config``'s weight and gradient) and the
    free ones evaluated as they are. A window held throughout makes no model call: its output is the one that
    implies its held values (the loop replaces every position in it by their noised values anyway). Returns the
    composed output and the per-window outputs."""
    batch = model_in.shape[0]
    rows = compositor.rows(batch, model_in.device)
    windows = compositor.split(model_in)
    mask = compositor.split(held.mask.to(model_in.device).expand(batch, *model_in.shape[1:]))
    values = compositor.split(held.values.to(model_in).expand(batch, *model_in.shape[1:]))
    inside = mask.flatten(1).all(dim=1) & (scheduler.abar(i) < 1)
    guided = mask.flatten(1).any(dim=1) & ~inside
    out = torch.empty_like(windows)
    if bool(inside.any()):
        implied = model_output_from_x0(values[inside], windows[inside], scheduler.abar(i), scheduler.prediction_type)
        out[inside] = implied.to(out.dtype)
    plain = torch.nonzero(~guided & ~inside).flatten()
    if plain.numel():
        out[plain] = compositor.evaluate(predict, windows[plain], t, rows.select(plain))
    some = torch.nonzero(guided).flatten()
    if some.numel():
        anchors = Anchors(mask[some], values[some])
        rows_g = rows.select(some)
        weight, gradient = config.reconstruction_weight, config.reconstruction_gradient
        out[some] = guided_model_output(
            predict, windows[some], i, t, rows_g, anchors, scheduler, compositor, weight, gradient,
            config.reconstruction_schedule,
        )  # fmt: skip
    return compositor.merge(out, batch), out
