"""Conditioning and CFG: per-row prompt tensors (a batch, or prompts placed along the windowed axis), the window
denoiser the core sees (both CFG branches of every row), the callback tensors and per-window callback state, and
the model's cache hooks per row group. Absolute imports only (the pipeline files load as custom pipelines)."""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable

import torch
from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion import rescale_noise_cfg

from cdgs_gen import (
    WindowRows,
)

logger = logging.getLogger(__name__)


def placed_prompt_weights(window_starts: torch.Tensor, window: int, length: int, num_prompts: int) -> torch.Tensor:
    """`(N,)` window starts along an axis -> `(N, K)` weights of K prompts placed along it (left to right, or in time).

    Prompt k sits at the centre of the k-th of K equal segments; a window takes the prompt(s) at its centre,
    interpolated linearly between neighbouring prompts (and the end prompts' own beyond the outermost centres).
    """
    centre = window_starts.double() + window / 2
    pos = (centre / length * num_prompts - 0.5).clamp(0, num_prompts - 1)
    lo = pos.floor().long()
    hi = (lo + 1).clamp(max=num_prompts - 1)
    frac = pos - lo
    weights = torch.zeros(len(window_starts), num_prompts, dtype=torch.float64, device=window_starts.device)
    weights.scatter_add_(1, lo[:, None], (1 - frac)[:, None])
    weights.scatter_add_(1, hi[:, None], frac[:, None])
    return weights


class RowConditioning:
    """Per-row text conditioning: one embedding set per prompt group, or prompts placed along the windowed axis.

    Args:
        tensors: name -> `(G or K, ...)` conditional tensors (e.g. prompt embeds, pooled embeds, time ids).
        negative: the same names for the unconditional branch (or None without CFG).
        num_candidates: B, so a row's prompt group is ``sample_index // B``.
        placement: when set, ``(window, length)`` of the last windowed axis: rows interpolate the K entries by their
            window's centre on that axis (prompts along a panorama's width, or a prompt schedule along time).
    """

    def __init__(self, tensors: dict, negative: dict | None, num_candidates: int, placement=None):
        # one negative prompt for a batch of prompts, as the parents take it: its row repeated
        if negative is not None:
            rows = {k: v.shape[0] for k, v in tensors.items()}
            negative = {k: v.expand(rows.get(k, 1), *v.shape[1:]) if len(v) == 1 else v for k, v in negative.items()}
        self.tensors, self.negative = tensors, negative
        self.num_candidates = num_candidates
        self.placement = placement

    def _select(self, tensors: dict, rows: WindowRows) -> dict:
        if self.placement is None:
            group = rows.sample_index // self.num_candidates
            return {k: v[group.to(v.device)] for k, v in tensors.items()}
        window, length = self.placement
        out = {}
        for k, v in tensors.items():
            w = placed_prompt_weights(rows.starts[:, -1], window, length, v.shape[0]).to(v.device, v.dtype)
            out[k] = torch.einsum("nk,k...->n...", w, v)
        return out

    def __call__(self, rows: WindowRows) -> tuple[dict, dict | None]:
        cond = self._select(self.tensors, rows)
        uncond = None if self.negative is None else self._select(self.negative, rows)
        return cond, uncond


def callback_tensors(conditioning: RowConditioning, names: dict[str, str], cfg: bool = True) -> dict:
    """The tensors a ``callback_on_step_end`` sees, in the parents' layout: ``names`` maps a callback name to a
    conditioning key; names starting with ``negative_`` are the unconditional tensor alone, the others are
    ``cat([negative, positive])`` while classifier-free guidance runs (``cfg``: diffusers' loop variables), else
    positive (as the parent's ``prompt_embeds`` after a CFG-cutoff callback kept ``[-1:]``)."""
    out = {}
    for name, key in names.items():
        negative = None if conditioning.negative is None else conditioning.negative[key]
        if name.startswith("negative_"):
            out[name] = negative
        else:
            positive = conditioning.tensors[key]
            out[name] = positive if negative is None or not cfg else torch.cat([negative, positive])
    return out


def read_back_callback(conditioning: RowConditioning, names: dict[str, str], outputs: dict) -> None:
    """Puts what a callback returned back into the conditioning: a tensor with twice the rows is split into
    (negative, positive) as the parents' layout has it, one with the positive rows replaces the positive (e.g.
    diffusers' CFG-cutoff callbacks keep ``[-1:]`` and set the guidance scale to 0)."""
    for name, key in names.items():
        if name not in outputs or outputs[name] is None:
            continue
        value = outputs[name]
        if name.startswith("negative_"):
            if conditioning.negative is not None:
                conditioning.negative[key] = value
            continue
        rows = conditioning.tensors[key].shape[0]
        if conditioning.negative is not None and value.shape[0] == 2 * rows:
            conditioning.negative[key], conditioning.tensors[key] = value[:rows], value[rows:]
        else:
            conditioning.tensors[key] = value


class CallbackStepState:
    """What a ``callback_on_step_end`` may change between steps (the conditioning tensors it is given, e.g. the
    CFG-cutoff callbacks' ``prompt_embeds[-1:]``, and ``pipe._guidance_scale``), kept per step of the schedule so that
    every run of the schedule sees the parent's state at its steps.

    The sequential composition runs the schedule once per window and then part of it in the harmonisation pass. On
    the parent a callback's change at step ``i`` holds for steps ``i + 1 ..``; here every window starts from the
    call's own state (as the parent starts its one schedule) and the pass, starting at step ``s``, from the state the
    first window had after step ``s - 1``. So diffusers' ``SDCFGCutoffCallback(cutoff_step_ratio=0.4)`` turns
    guidance off for the last 60% of every window's schedule and for the whole pass (which starts at 0.8), and a
    callback that adds 1 to the guidance scale per step leaves ``guidance_scale + num_timesteps`` at the end, as on
    the parent."""

    def __init__(self, pipe, conditioning: RowConditioning):
        self.pipe, self.conditioning = pipe, conditioning
        self.initial = self._snapshot()
        self.after: dict[int, tuple] = {}

    def _snapshot(self) -> tuple:
        negative = self.conditioning.negative
        return (
            dict(self.conditioning.tensors),
            None if negative is None else dict(negative),
            getattr(self.pipe, "_guidance_scale", None),
        )

    def record(self, i: int) -> None:
        """After the callback at step ``i``: the first run of the schedule to reach ``i`` sets its state."""
        self.after.setdefault(i, self._snapshot())

    def restart(self, first: int) -> None:
        """Before a run of the schedule that starts at step ``first``."""
        state = self.initial if first == 0 else self.after.get(first - 1)
        if state is None:
            return
        tensors, negative, scale = state
        self.conditioning.tensors = dict(tensors)
        self.conditioning.negative = None if negative is None else dict(negative)
        if scale is not None:
            self.pipe._guidance_scale = scale


class ModelCaches:
    """diffusers' cache hooks (``model.enable_cache(FirstBlockCacheConfig(...))``, ``FasterCacheConfig``,
    ``PyramidAttentionBroadcastConfig``) on a model that a composition asks for many windows.

    Each hook keeps state from one model call to the next (the previous call's first-block residual, cached attention
    outputs, an iteration count) and assumes the calls follow one latent through its schedule, as the parent's loop
    does. A composition interleaves windows (and candidates) in one step, so here every group of window rows (the same
    rows at every step) gets its own state: first-block cache through ``model.cache_context(key)`` (its states are
    kept per context name), the hooks with one plain ``state`` (FasterCache, pyramid attention broadcast) by swapping
    a state per key in around the call. Every run of the schedule (each window of the sequential composition, the
    harmonisation pass) starts with fresh states (:meth:`restart`). Calls made with ``fresh=True`` (the curvature
    scores, at other levels than the sampler's, and the probes of reconstruction guidance, ``WindowRows.probe``:
    a first-block cache would take a probe's small move for no change and return the step's output) get a new state
    each time, which every hook computes in full.

    Memory: a state holds cached activations of its rows, so the parallel compositions keep one per row group (up to
    the whole canvas's worth), the sequential one one window's.
    """

    def __init__(self, model):
        self.model = model
        self.enabled = bool(getattr(model, "is_cache_enabled", False))
        self.states: dict[str, list] = {}
        self._fresh = 0
        # found once: the hooks are fixed for the call, and walking every module per model call would be hot-path work
        self.hooks = self._plain_state_hooks() if self.enabled else []

    def _plain_state_hooks(self) -> list:
        hooks = []
        for module in self.model.modules():
            registry = getattr(module, "_diffusers_hook", None)
            if registry is None:
                continue
            for hook in registry.hooks.values():
                if getattr(hook, "_is_stateful", False) and hasattr(hook, "state"):
                    hooks.append(hook)
        return hooks

    def restart(self) -> None:
        """Before a run of the schedule: every state starts again."""
        if self.enabled:
            self.states.clear()
            self.model._reset_stateful_cache()

    @contextlib.contextmanager
    def context(self, rows: WindowRows, fresh: bool = False):
        if not self.enabled:
            yield
            return
        if fresh:
            self._fresh += 1
            key = f"fresh {self._fresh}"
        else:
            key = f"rows {rows.sample_index.tolist()} at {rows.starts.tolist()}"
        saved = self.states.get(key)
        for j, hook in enumerate(self.hooks):
            hook.state = saved[j] if saved is not None else type(hook.state)()
        try:
            with self.model.cache_context(key):
                yield
        finally:
            if not fresh:
                self.states[key] = [hook.state for hook in self.hooks]


def make_cfg_predictor(
    pipe,
    conditioning: RowConditioning,
    model_call: Callable,
    use_cfg: bool | None = None,
    guidance_scale: float | None = None,
    caches: ModelCaches | None = None,
    fresh_cache: bool = False,
    scale_at: Callable[[torch.Tensor], float] | None = None,
):
    """The window denoiser for the core: the model on both CFG branches of every row, paired explicitly.

    ``model_call(model_input, t, per_row_tensors) -> output`` runs the denoiser (UNet or transformer). With
    ``guidance_scale=None`` the scale (and ``guidance_rescale`` where the pipeline has it) is read from the pipeline at
    every call, so a step-end callback or a dynamic schedule may change it; a number fixes it (the scoring predictor,
    see ``inversion_guidance_scale``). ``use_cfg`` fixes whether both branches run; by default the pipeline's
    ``do_classifier_free_guidance`` decides at every call (with a fixed scale: scale > 1 and a negative branch).
    ``caches`` gives every call its row group's state of the model's cache hooks (:class:`ModelCaches`; a new one
    per call with ``fresh_cache``). ``scale_at(t)`` is a scale schedule over the levels (CogVideoX's dynamic CFG),
    used in place of the pipeline's scale when ``guidance_scale`` is None.
    """
    caches = caches or ModelCaches(None)

    def cfg_on() -> bool:
        if use_cfg is not None:
            return use_cfg
        if guidance_scale is not None:
            return guidance_scale > 1 and conditioning.negative is not None
        return pipe.do_classifier_free_guidance

    def predict(windows: torch.Tensor, t: torch.Tensor, rows: WindowRows) -> torch.Tensor:
        cond, uncond = conditioning(rows)
        on = cfg_on()
        with caches.context(rows, fresh=fresh_cache or rows.probe):
            if not on:
                return model_call(windows, t, cond)
            both = {k: torch.cat([uncond[k], cond[k]]) for k in cond}
            out = model_call(torch.cat([windows, windows]), t, both)
        out_uncond, out_text = out.chunk(2)
        if guidance_scale is not None:
            scale = guidance_scale
        else:
            scale = pipe.guidance_scale if scale_at is None else scale_at(t)
        guided = out_uncond + scale * (out_text - out_uncond)
        if getattr(pipe, "guidance_rescale", 0.0) > 0.0:
            guided = rescale_noise_cfg(guided, out_text, guidance_rescale=pipe.guidance_rescale)
        renormalize = getattr(pipe, "_renormalize_guided", None)  # a family's own rescale (Qwen-Image's)
        if renormalize is not None:
            guided = renormalize(guided, out_text)
        return guided

    return predict


def _token_rows(embeds, mask) -> tuple[torch.Tensor, torch.Tensor]:
    """`(N, L, D)` embeds and their `(N, L)` mask (None: every token), or a list of `(L_i, D)` per-prompt embeds
    (Z-Image's) -> `(N, L, D)` rows zero-padded to the longest and their boolean mask."""
    if isinstance(embeds, torch.Tensor):
        full = torch.ones(embeds.shape[:2], dtype=torch.bool, device=embeds.device)
        return embeds, full if mask is None else mask.bool()
    longest = max(e.shape[0] for e in embeds)
    rows = embeds[0].new_zeros(len(embeds), longest, embeds[0].shape[-1])
    mask = torch.zeros(len(embeds), longest, dtype=torch.bool, device=embeds[0].device)
    for i, e in enumerate(embeds):
        rows[i, : e.shape[0]], mask[i, : e.shape[0]] = e, True
    return rows, mask


def masked_text_rows(*texts) -> list[dict]:
    """Prompt embeddings of their own token lengths as row tensors: each ``(embeds, mask)`` of ``texts`` (see
    :func:`_token_rows`) -> ``{"prompt_embeds": (N, L, D), "prompt_mask": (N, L)}``, all padded with masked zeros
    to one length ``L``, so that a CFG pair of two lengths runs as one batch (a text's tokens keep their
    positions; the padding is masked)."""
    rows = [_token_rows(embeds, mask) for embeds, mask in texts]
    length = max(r.shape[1] for r, _ in rows)
    pad = torch.nn.functional.pad
    return [
        {"prompt_embeds": pad(r, (0, 0, 0, length - r.shape[1])), "prompt_mask": pad(m, (0, length - m.shape[1]))}
        for r, m in rows
    ]


def guider_cfg(guider, guidance_scale: float | None = None) -> tuple[bool, float]:
    """A diffusers ``ClassifierFreeGuidance`` guider (see :func:`check_cfg_guider`) as the shared predictor's CFG:
    whether it runs and its weight ``w`` on ``uncond + w (cond - uncond)``, by the guider's rule (off when disabled or
    at the identity scale; ``use_original_formulation``'s ``cond + s (cond - uncond)`` is ``w = s + 1``).
    ``guidance_scale`` overrides the guider's scale (None: the guider's)."""
    scale = float(guider.guidance_scale if guidance_scale is None else guidance_scale)
    original = bool(guider.use_original_formulation)
    on = bool(guider._enabled) and not math.isclose(scale, 0.0 if original else 1.0)  # the guider's own test
    return on, scale + 1 if original else scale


def check_cfg_guider(guider) -> None:
    """The guiders the shared predictor mirrors: ``ClassifierFreeGuidance`` over every step (its rescale is the
    pipeline's ``guidance_rescale``); another guider, or one that starts or stops part-way, is refused."""
    from diffusers.guiders import ClassifierFreeGuidance

    start, stop = getattr(guider, "_start", None), getattr(guider, "_stop", None)
    if type(guider) is not ClassifierFreeGuidance or (start, stop) != (0.0, 1.0):
        raise ValueError(
            "`guider` must be a ClassifierFreeGuidance over every step (start 0, stop 1) for the CDGS pipeline, got "
            f"{type(guider).__name__} (start {start}, stop {stop})."
        )


def prompt_batch_size(prompt, prompt_embeds, placed: bool) -> int:
    """How many outputs-per-candidate groups a call makes: 1 for a placed prompt list or a single prompt."""
    if placed or isinstance(prompt, str):
        return 1
    if prompt is not None:
        return len(prompt)
    return len(prompt_embeds)  # a tensor's rows, or a list of per-prompt tensors (Z-Image's)


@contextlib.contextmanager
def checkpointed(model):
    """``model`` (a diffusers UNet / transformer) with gradient checkpointing on for the calls inside, as it was after:
    a call that reconstruction guidance differentiates then keeps one block's activations at a time instead of the
    whole forward pass's (a Wan 14B window's would not fit one GPU), for about one more forward pass of compute. A
    model without checkpointing support is called as it is."""
    switch = bool(getattr(model, "_supports_gradient_checkpointing", False)) and not model.is_gradient_checkpointing
    if switch:
        model.enable_gradient_checkpointing()
    try:
        yield
    finally:
        if switch:
            model.disable_gradient_checkpointing()
