"""Everything the three CDGS pipelines share, in one module: per-row text conditioning, the classifier-free-guidance
window predictor, scheduler replacement, generator handling, and the mixins that turn a call's arguments into one
validated :class:`~cdgs_gen.CDGSConfig`, run the core's search with diffusers' callback / progress / interrupt
conventions, and (for the two panorama pipelines) denoise and decode a panorama.

A latent goes from a pipeline's ``__call__`` through this file into the core (:func:`cdgs_gen.guided_search`, which
hands windows to :class:`cdgs_gen.WindowCompositor`) and back here to the predictor that calls the UNet or
transformer. The core hands the predictor a batch of windows with their :class:`~cdgs_gen.WindowRows`; a row's
candidate says which prompt it belongs to, and its window position says which placed prompt(s) it sees. Absolute
imports only (the pipeline files load as diffusers custom pipelines).
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import PIL.Image
import torch
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback
from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion import rescale_noise_cfg
from diffusers.utils import BaseOutput

from cdgs_gen import (
    PARALLEL_MODES,
    CDGSConfig,
    ResamplingScheduler,
    SearchGroup,
    SearchResult,
    WindowCompositor,
    WindowRows,
    check_eta_supported,
    check_scheduler_supported,
    guided_search,
    plan_windows,
)
from cdgs_gen.resampling import SCHEDULER_CHOICES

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
    scores, at other levels than the sampler's) get a new state each time, which every hook computes in full.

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
):
    """The window denoiser for the core: the model on both CFG branches of every row, paired explicitly.

    ``model_call(model_input, t, per_row_tensors) -> output`` runs the denoiser (UNet or transformer). With
    ``guidance_scale=None`` the scale (and ``guidance_rescale`` where the pipeline has it) is read from the pipeline at
    every call, so a step-end callback or a dynamic schedule may change it; a number fixes it (the scoring predictor,
    see ``inversion_guidance_scale``). ``use_cfg`` fixes whether both branches run; by default the pipeline's
    ``do_classifier_free_guidance`` decides at every call (with a fixed scale: scale > 1 and a negative branch).
    ``caches`` gives every call its row group's state of the model's cache hooks (:class:`ModelCaches`; a new one
    per call with ``fresh_cache``).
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
        with caches.context(rows, fresh=fresh_cache):
            if not on:
                return model_call(windows, t, cond)
            both = {k: torch.cat([uncond[k], cond[k]]) for k in cond}
            out = model_call(torch.cat([windows, windows]), t, both)
        out_uncond, out_text = out.chunk(2)
        scale = pipe.guidance_scale if guidance_scale is None else guidance_scale
        guided = out_uncond + scale * (out_text - out_uncond)
        if getattr(pipe, "guidance_rescale", 0.0) > 0.0:
            guided = rescale_noise_cfg(guided, out_text, guidance_rescale=pipe.guidance_rescale)
        return guided

    return predict


def prompt_batch_size(prompt, prompt_embeds, placed: bool) -> int:
    """How many outputs-per-candidate groups a call makes: 1 for a placed prompt list or a single prompt."""
    if placed or isinstance(prompt, str):
        return 1
    if prompt is not None:
        return len(prompt)
    return prompt_embeds.shape[0]


def scheduler_from_config(name: str, config) -> object:
    """A supported scheduler built from another scheduler's config (noise schedule, prediction type, timestep spacing
    and offset kept). ``name`` is a key of :data:`SCHEDULER_CHOICES`. DDIM is built with ``clip_sample=False`` unless
    the config says otherwise: the schedulers it replaces (PNDM) never clip, and latents are not in [-1, 1]."""
    import diffusers

    if name not in SCHEDULER_CHOICES:
        raise ValueError(f"`scheduler` must be one of {tuple(SCHEDULER_CHOICES)}, got {name!r}.")
    cls = getattr(diffusers, SCHEDULER_CHOICES[name])
    overrides = {}
    if name == "ddim" and "clip_sample" not in dict(config):
        overrides["clip_sample"] = False
    if name == "dpm++":
        overrides["algorithm_type"] = "dpmsolver++"
    return cls.from_config(config, **overrides)


def ensure_supported_scheduler(pipe, fallback: str) -> None:
    """Real checkpoints ship schedulers the core cannot resample with (Stable Diffusion 1.x / 2.x ship PNDM): replace
    the pipeline's scheduler by ``fallback`` built from its config, and say so in one logged line. A supported
    scheduler is left as it is."""
    try:
        check_scheduler_supported(pipe.scheduler)
        return
    except ValueError:
        pass
    before = type(pipe.scheduler).__name__
    pipe.scheduler = scheduler_from_config(fallback, pipe.scheduler.config)
    logger.warning(
        "%s is not supported by CDGS resampling: using %s built from its config (same noise schedule, prediction "
        "type, spacing and offset). Choose another with `pipe.scheduler = EulerDiscreteScheduler.from_config("
        "pipe.scheduler.config)` or `cdgs-gen --scheduler {%s}`.",
        before,
        type(pipe.scheduler).__name__,
        "|".join(SCHEDULER_CHOICES),
    )


def candidate_generators(generator, batch_size: int, num_outputs: int, num_candidates: int):
    """Accepts diffusers' meaning of a generator list, one per output image (``batch_size * num_outputs``), as well as
    one per candidate (``batch_size * num_candidates``) or a single generator shared by a batch, and returns what the
    core takes (one, or one per candidate). Each output's generator seeds its share of the candidates from its own
    stream, so the same list gives the same result, and a prompt in a batch gets what it gets alone with its
    generator (a single generator for a single output counts as that output's)."""
    rows, outputs = batch_size * num_candidates, batch_size * num_outputs
    if isinstance(generator, torch.Generator) and outputs == 1:
        generator = [generator]  # the generator of the only output: a batch of one gives what a batch of many does
    if not isinstance(generator, list):
        return generator
    if len(generator) == rows:
        return generator
    if len(generator) != outputs:
        raise ValueError(
            f"`generator` is a list of {len(generator)}; pass one generator, one per output image ({outputs} = batch "
            f"{batch_size} x {num_outputs}) or one per candidate ({rows} = batch {batch_size} x {num_candidates})."
        )
    derived = []
    for group in range(batch_size):
        sources = generator[group * num_outputs : (group + 1) * num_outputs]
        for k in range(num_candidates):
            source = sources[k % num_outputs]
            seed = int(torch.randint(0, 2**62, (1,), generator=source, device=source.device).item())
            derived.append(torch.Generator(device=source.device).manual_seed(seed))
    return derived


# -- one call: its arguments, its search config, the search run ------------------------------------------------------

OUTPUT_TYPES = ("pil", "np", "pt", "latent")
# The search knobs every pipeline takes flat (diffusers style): None keeps ``search``'s value (or the preset's).
SEARCH_KNOBS = ("elite_fraction", "max_resample", "exploration_end", "pruning_end", "inversion_fraction")
INVERSION_GUIDANCE_CHOICES = "None (the call's guidance_scale), 'sampling', or a number >= 0"


def call_arguments(frame_locals: dict) -> SimpleNamespace:
    """A call's own arguments by the names of its signature (``locals()`` at the top of ``__call__``), so that the
    shared code reads every knob where the user set it and none is forwarded by hand."""
    return SimpleNamespace(**{k: v for k, v in frame_locals.items() if k not in ("self", "__class__")})


class CDGSPipelineMixin:
    """What every CDGS pipeline adds to its diffusers parent.

    A subclass sets ``_cdgs_methods`` (the ``method`` values it offers), ``_cdgs_preset`` (the
    :meth:`CDGSConfig.preset` its defaults come from), ``_cdgs_scheduler`` (the scheduler built when the loaded one
    cannot be resampled with) and ``_cdgs_outputs`` (the name of its outputs-per-prompt argument), and implements
    ``_cdgs_defaults(args)`` (fills the geometry a call left None) and ``_check_cdgs(args)`` (its own checks, called
    from its ``check_inputs``).
    """

    _cdgs_methods: tuple[str, ...] = ()
    _cdgs_preset: str = "panorama"
    _cdgs_scheduler: str = "ddim"
    _cdgs_outputs: str = "num_images_per_prompt"

    # -- arguments -----------------------------------------------------------------------------------------------
    def _begin_call(self, frame_locals: dict) -> tuple[SimpleNamespace, CDGSConfig]:
        """Everything a call does before it encodes its prompts: defaults, the scheduler swap, the search config
        (validated once, in :class:`CDGSConfig`) and every input check (``check_inputs``, the parent's included)."""
        args = call_arguments(frame_locals)
        callback = args.callback_on_step_end
        if isinstance(callback, (PipelineCallback, MultiPipelineCallbacks)):
            args.callback_on_step_end_tensor_inputs = callback.tensor_inputs
        args.callback_on_step_end_tensor_inputs = args.callback_on_step_end_tensor_inputs or ["latents"]
        ensure_supported_scheduler(self, self._cdgs_scheduler)
        self._check_call_numbers(args)
        config = self._search_config(args)
        self._cdgs_defaults(args)
        names = [n for n in inspect.signature(self.check_inputs).parameters if n != "cdgs"]
        self.check_inputs(**{n: getattr(args, n, None) for n in names}, cdgs=args)
        args.search_group = self._search_group(args)
        for name, signature in (("callback_on_estimate", "(pipe, i, x0)"), ("callback_on_prune", "(pipe, record)")):
            hook = getattr(args, name)
            if hook is not None and not callable(hook):
                raise ValueError(f"`{name}` must be None or a callable {signature}, got {type(hook).__name__}.")
        return args, config

    def _search_group(self, args) -> SearchGroup | None:
        """``parallel`` as the core's :class:`SearchGroup` (None for one process), checked before any work."""
        parallel = args.parallel
        if parallel is None:
            return None
        if isinstance(parallel, str) and parallel in PARALLEL_MODES:
            group = SearchGroup(parallel)
        elif isinstance(parallel, SearchGroup):
            group = parallel
        else:
            raise ValueError(
                f"`parallel` must be None, one of {PARALLEL_MODES} or a cdgs_gen.SearchGroup, got {parallel!r}."
            )
        if args.method == "syncdiffusion":
            raise ValueError(
                "`parallel` is not offered with `method='syncdiffusion'`: its LPIPS guidance back-propagates through "
                "the UNet and the VAE outside the window composition; run it on one process per item (the CLI's "
                "`--parallel items`)."
            )
        group.check_population(args.population)
        return group

    @staticmethod
    def _decodes_here(args) -> bool:
        """Whether this process decodes the result: always alone, process 0 only in a parallel call."""
        return args.search_group is None or args.search_group.is_main

    def validate_call(self, **kwargs) -> CDGSConfig:
        """Runs every check a call with these keyword arguments would run, without encoding or generating anything
        (the CLI checks a whole prompt file before its first item). Returns the call's search config."""
        bound = inspect.signature(self.__call__).bind(**kwargs)
        bound.apply_defaults()
        return self._begin_call(dict(bound.arguments))[1]

    def _search_config(self, args: SimpleNamespace) -> CDGSConfig:
        """``args.search`` (or the preset) with the call's flat knobs on top. ``args.method`` and
        ``args.num_candidates`` are resolved in place: None takes ``search``'s value, else ``"cdgs"`` and the
        preset's population for cdgs, one candidate per output for the baselines."""
        search = args.search
        if search is not None and not isinstance(search, CDGSConfig):
            raise ValueError(f"`search` must be a cdgs_gen.CDGSConfig or None, got {type(search).__name__}.")
        if args.method is None:
            args.method = search.method if search is not None else "cdgs"
        if args.method not in self._cdgs_methods:
            raise ValueError(f"`method` must be one of {self._cdgs_methods}, got {args.method!r}.")
        num_outputs = getattr(args, self._cdgs_outputs)  # validated with the rest, by CDGSConfig (num_outputs)
        base = search if search is not None else CDGSConfig.preset(self._cdgs_preset)
        if args.num_candidates is None:
            if search is not None:
                args.num_candidates = search.num_candidates
            else:  # cdgs: the preset's population, grown to hold every output; the baselines: one per output
                wanted = num_outputs if isinstance(num_outputs, int) and not isinstance(num_outputs, bool) else 1
                args.num_candidates = max(base.num_candidates, wanted) if args.method == "cdgs" else wanted
        g = args.inversion_guidance_scale
        if not (g is None or g == "sampling" or (isinstance(g, (int, float)) and not isinstance(g, bool) and g >= 0)):
            raise ValueError(f"`inversion_guidance_scale` must be {INVERSION_GUIDANCE_CHOICES}, got {g!r}.")
        knobs = {k: getattr(args, k) for k in SEARCH_KNOBS + ("eta", "return_history") if getattr(args, k) is not None}
        config = base.replace(
            method="multidiffusion" if args.method == "syncdiffusion" else args.method,
            num_candidates=args.num_candidates,
            num_outputs=num_outputs,
            **knobs,
        )
        check_eta_supported(self.scheduler, config.eta)
        if config.scores_final() or (config.method == "cdgs" and config.prune_score == "curvature"):
            # the curvature needs two inversion levels with abar > 0: a too-short schedule is refused here, not at
            # the first prune (CogVideoX's zero-terminal-SNR first level does not count)
            from cdgs_gen.search import inversion_levels

            probe = copy.deepcopy(self.scheduler)
            probe.set_timesteps(args.num_inference_steps)
            try:
                inversion_levels(ResamplingScheduler(probe), config)
            except ValueError as error:
                raise ValueError(f"`num_inference_steps`={args.num_inference_steps}: {error}") from None
        return config

    def _check_call_numbers(self, args) -> None:
        """What every call takes: a positive step count, a finite guidance scale, a known output type."""
        steps = args.num_inference_steps
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise ValueError(f"`num_inference_steps` must be an int >= 1, got {steps!r}.")
        g = args.guidance_scale
        if not isinstance(g, (int, float)) or isinstance(g, bool) or not math.isfinite(g):
            raise ValueError(f"`guidance_scale` must be a finite number, got {g!r}.")
        if args.output_type not in OUTPUT_TYPES:
            raise ValueError(f"`output_type` must be one of {OUTPUT_TYPES}, got {args.output_type!r}.")

    def _check_latents(self, args, shape: tuple[int, ...]) -> None:
        """Caller latents: a floating tensor of the population's shape, every value finite (checked before work)."""
        latents = args.latents
        if latents is None:
            return
        if not isinstance(latents, torch.Tensor) or not latents.is_floating_point():
            raise ValueError(f"`latents` must be a floating-point tensor, got {type(latents).__name__}.")
        if tuple(latents.shape) != tuple(shape):
            raise ValueError(
                f"`latents` must have shape {tuple(shape)} (batch x num_candidates first), got {tuple(latents.shape)}."
            )
        if not torch.isfinite(latents).all():
            raise ValueError("`latents` has NaN or infinite values.")

    def _check_batching_and_layout(self, args, layouts: tuple[str, str], placed_meaning: str) -> None:
        """``max_batch_windows``, and ``prompt_layout`` among ``layouts`` (a batch, or placed prompts: then
        ``prompt`` must be a non-empty list of str)."""
        mbw = args.max_batch_windows
        if mbw is not None and (not isinstance(mbw, int) or isinstance(mbw, bool) or mbw < 1):
            raise ValueError(f"`max_batch_windows` must be None or a positive int, got {mbw!r}.")
        if args.prompt_layout not in layouts:
            raise ValueError(f"`prompt_layout` must be one of {layouts}, got {args.prompt_layout!r}.")
        prompt = args.prompt
        if args.prompt_layout != layouts[0] and not (
            isinstance(prompt, (list, tuple)) and len(prompt) >= 1 and all(isinstance(p, str) for p in prompt)
        ):
            raise ValueError(
                f"`prompt_layout={args.prompt_layout!r}` {placed_meaning}; `prompt` must be a non-empty list of str, "
                f"got {prompt!r}."
            )

    # -- the search ----------------------------------------------------------------------------------------------
    def _predictors(self, args, conditioning: RowConditioning, model_call: Callable, use_cfg: bool | None = None):
        """The sampling predictor and the scoring one. Scores (prunes and the final ranking) are measured at one
        guidance scale for the whole call: ``inversion_guidance_scale`` (default the call's ``guidance_scale``), so a
        dynamic CFG schedule or a step-end callback that changes the sampling scale does not change the field the
        candidates are ranked in; ``"sampling"`` scores with whatever scale the sampler has at that moment.
        Returns ``(predict, score_predict, caches)``: the model's cache hooks (:class:`ModelCaches`) keep a state per
        row group for sampling and compute the scores in full."""
        caches = ModelCaches(getattr(self, "transformer", None) or getattr(self, "unet", None))
        predict = make_cfg_predictor(self, conditioning, model_call, use_cfg=use_cfg, caches=caches)
        g = args.inversion_guidance_scale
        if g == "sampling":
            score = make_cfg_predictor(self, conditioning, model_call, use_cfg, caches=caches, fresh_cache=True)
            return predict, score, caches
        scale = float(args.guidance_scale if g is None else g)
        score_use_cfg = None if use_cfg is None else (use_cfg and scale > 1)
        score = make_cfg_predictor(
            self, conditioning, model_call, score_use_cfg, scale, caches=caches, fresh_cache=True
        )
        return predict, score, caches

    def _run_search(
        self,
        args,
        config: CDGSConfig,
        predictors: tuple,
        latents: torch.Tensor,
        compositor: WindowCompositor,
        conditioning: RowConditioning,
        callback_names: dict[str, str],
        generator,
        guidance=None,
        anchors=None,
    ) -> SearchResult:
        """The core's search with diffusers' conventions: ``callback_on_step_end`` sees the parent's tensors (and
        what it returns is read back), the pipeline's progress bar, ``pipe._interrupt`` stops the loop."""
        callback = args.callback_on_step_end
        tensor_inputs = args.callback_on_step_end_tensor_inputs
        per_step = CallbackStepState(self, conditioning)

        def step_callback(i, t, current):
            if callback is None:
                return None
            # the parent's loop variables: SD / SDXL decide CFG at every step (a cutoff callback turns it off);
            # CogVideoX fixes it at the call's start (no negative branch in ``conditioning`` without it)
            cfg = bool(getattr(self, "do_classifier_free_guidance", conditioning.negative is not None))
            local = {"latents": current, **callback_tensors(conditioning, callback_names, cfg)}
            outputs = callback(self, i, t, {k: local[k] for k in tensor_inputs}) or {}
            read_back_callback(conditioning, callback_names, outputs)
            per_step.record(i)
            return outputs.get("latents")

        def progress(total):
            bar = self.progress_bar(total=total)
            if "desc" not in getattr(self, "_progress_bar_config", {}):  # a caller's own label (the CLI's item) stays
                bar.set_description(f"CDGS {args.method}")
            return bar

        predict, score_predict, caches = predictors

        def schedule_started(first):
            caches.restart()
            if callback is not None:
                per_step.restart(first)

        return guided_search(
            predict,
            latents,
            ResamplingScheduler(self.scheduler),
            compositor,
            config,
            generator=generator,
            anchors=anchors,
            step_callback=step_callback,
            progress_bar=progress,
            guidance=guidance,
            interrupt=lambda: bool(getattr(self, "_interrupt", False)),
            score_predict=score_predict,
            group=args.search_group,
            estimate_callback=None if args.callback_on_estimate is None else self._estimates(args),
            prune_callback=None if args.callback_on_prune is None else (lambda r: args.callback_on_prune(self, r)),
            schedule_start_callback=schedule_started,
        )

    def _estimates(self, args):
        """``callback_on_estimate(pipe, i, x0)`` as the core's estimate hook."""
        return lambda i, x0: args.callback_on_estimate(self, i, x0)


# -- panoramas --------------------------------------------------------------------------------------------------------

PANORAMA_METHODS = ("multidiffusion", "resample", "cdgs", "spotdiffusion", "sequential", "syncdiffusion")
PROMPT_LAYOUTS = ("batch", "width")
DECODE_MODES = ("auto", "full", "tiled")
# SyncDiffusion's README-recommended settings (REFERENCES.md): w0 = 20, decay 0.95, 10 sync steps, stride 16.
SYNC_DEFAULTS = {"sync_weight": 20.0, "sync_decay": 0.95, "sync_steps": 10}


@dataclass
class CDGSPanoramaPipelineOutput(BaseOutput):
    """Output of the CDGS panorama pipelines.

    Attributes:
        images: `batch_size * num_images_per_prompt` panoramas (PIL images, numpy `(N, H, W, 3)` in [0, 1], a
            `(N, 3, H, W)` tensor in [0, 1], or latents), per prompt the best candidate first.
        scores: `(batch_size, num_images_per_prompt)` final curvature scores (lower is better), or None when the
            population was not ranked (one candidate per output).
        nsfw_content_detected: per image, as in ``StableDiffusionPipelineOutput`` (None without a safety checker).
        history: per-step search records (resample count, candidate scores, survivors) when requested.
        window_evaluations: UNet window-evaluations per phase (sample / prune / final / sync); a CFG pair counts once.
    """

    images: list[PIL.Image.Image] | np.ndarray | torch.Tensor
    scores: torch.Tensor | None
    nsfw_content_detected: list[bool] | None
    history: list | None
    window_evaluations: dict[str, int]


def default_stride(window: int) -> int:
    """Two-fold overlap (stride = window / 2, merge weight 0.5), the paper's composition: at 512x4608 with 64-px
    latent windows that is 17 windows, against MultiDiffusion's 65 at stride 8 (see the README's geometry table)."""
    return max(1, window // 2)


def default_window_size(unet) -> int:
    size = unet.config.sample_size
    return size if isinstance(size, int) else int(size[-1])


def panorama_compositor(
    latent_height: int, latent_width: int, window: int, stride: int, circular: bool, max_batch: int | None
) -> WindowCompositor:
    """Windows along the width (wrapped when circular); tall panoramas also get windows down the height."""
    plans = {3: plan_windows(latent_width, window, stride, circular=circular)}
    if latent_height > window:
        plans[2] = plan_windows(latent_height, window, stride)
    return WindowCompositor(plans, max_batch=max_batch)


@contextlib.contextmanager
def vae_tiling(vae, enabled: bool):
    """Temporarily switches the VAE's tiled decoding on (restoring the caller's setting afterwards)."""
    before = getattr(vae, "use_tiling", False)
    if enabled and not before:
        vae.enable_tiling()
    try:
        yield
    finally:
        if enabled and not before:
            vae.disable_tiling()


def decode_panorama(
    decode: Callable, vae, latents: torch.Tensor, circular: bool, window: int, decode_mode: str, vae_scale_factor: int
) -> torch.Tensor:
    """Decodes a wide latent without running out of memory; with circular padding the seam is wrapped.

    ``decode_mode="tiled"`` (or ``"auto"`` for latents wider than two windows) uses the VAE's own tiled decode,
    whose tiles are blended over their overlaps. For 360-degree panoramas the latent is padded with its own far
    columns before decoding and the padding cropped after, so the decoder sees the wrap-around neighbourhood.
    """
    tiled = decode_mode == "tiled" or (decode_mode == "auto" and latents.shape[-1] > 2 * window)
    pad = min(max(window // 4, 1), latents.shape[-1]) if circular else 0
    if pad:
        latents = torch.cat([latents[..., -pad:], latents, latents[..., :pad]], dim=-1)
    with vae_tiling(vae, tiled):
        image = decode(latents)
    if pad:
        crop = pad * vae_scale_factor
        image = image[..., crop:-crop]
    return image


IMAGE_POSITIONS = ("left", "center", "right")


def image_pixels(image, name: str = "image") -> torch.Tensor:
    """One image (PIL, `(H, W, 3)` array or `(3, H, W)` / `(1, 3, H, W)` tensor; arrays and tensors in [0, 1], uint8
    arrays in 0..255) -> `(1, 3, H, W)` float in [-1, 1], at its own size (never resized)."""
    if isinstance(image, PIL.Image.Image):
        array = np.asarray(image.convert("RGB"), dtype=np.float32) / 255
        pixels = torch.from_numpy(array.copy()).permute(2, 0, 1)[None]
    elif isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[-1] == 3:
        array = image.astype(np.float32) / (255 if image.dtype == np.uint8 else 1)
        pixels = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
    elif isinstance(image, torch.Tensor) and image.ndim in (3, 4) and image.shape[-3] == 3:
        pixels = (image if image.ndim == 4 else image[None]).float()
        if pixels.shape[0] != 1:
            raise ValueError(f"`{name}` must be one image per entry, got a tensor batch of {pixels.shape[0]}.")
    else:
        described = tuple(image.shape) if hasattr(image, "shape") else type(image).__name__
        raise ValueError(f"`{name}` must be a PIL image, an (H, W, 3) array or a (3, H, W) tensor, got {described}.")
    low, high = float(pixels.min()), float(pixels.max())
    if not (math.isfinite(low) and math.isfinite(high)) or low < -1e-3 or high > 1 + 1e-3:
        raise ValueError(f"`{name}` values must lie in [0, 1] (or 0..255 for uint8), got [{low:.3f}, {high:.3f}].")
    return pixels * 2 - 1


def vae_encode(vae, pixels: torch.Tensor) -> torch.Tensor:
    """`(N, 3, H, W)` pixels in [-1, 1] -> the latents the UNet sees: the posterior's mode, scaled (and, for VAEs with
    ``latents_mean`` / ``latents_std``, normalised) exactly as the pipelines' decode undoes it."""
    from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion_img2img import retrieve_latents

    z = retrieve_latents(vae.encode(pixels.to(vae.device, vae.dtype)), sample_mode="argmax")
    cfg = vae.config
    mean, std = getattr(cfg, "latents_mean", None), getattr(cfg, "latents_std", None)
    if mean is not None and std is not None:
        m = torch.tensor(mean).view(1, -1, 1, 1).to(z)
        s = torch.tensor(std).view(1, -1, 1, 1).to(z)
        return (z - m) * cfg.scaling_factor / s
    return z * cfg.scaling_factor


@dataclass
class PlacedImage:
    """An image to keep in a panorama: `(1, 3, h, w)` pixels in [-1, 1] and its top-left corner in pixels."""

    pixels: torch.Tensor
    top: int
    left: int

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.pixels.shape[-2:])


def place_images(image, image_position, height: int, width: int, factor: int) -> list[PlacedImage]:
    """Validates ``image`` / ``image_position`` against a ``height`` x ``width`` panorama on a latent grid of
    ``factor`` px; each error names the argument. An image lower than the panorama is centred vertically (on the
    grid); ``image_position`` is the left edge in px (a multiple of ``factor``) or ``"left"`` / ``"center"`` /
    ``"right"``, one per image (None: ``"left"`` for a single image)."""
    if image is None:
        if image_position is not None:
            raise ValueError(f"`image_position` {image_position!r} was given without an `image`.")
        return []
    images = list(image) if isinstance(image, (list, tuple)) else [image]
    if not images:
        raise ValueError("`image` is an empty list; pass None for no image.")
    if image_position is None:
        if len(images) > 1:
            raise ValueError(f"`image_position` is needed for {len(images)} images: one position per image.")
        positions = ["left"]
    else:
        positions = list(image_position) if isinstance(image_position, (list, tuple)) else [image_position]
    if len(positions) != len(images):
        raise ValueError(
            f"`image_position` must give one position per image ({len(images)}), got {len(positions)}: {positions!r}."
        )
    placed = []
    for k, (img, pos) in enumerate(zip(images, positions)):
        name = "image" if len(images) == 1 else f"image[{k}]"
        pixels = image_pixels(img, name)
        h, w = pixels.shape[-2:]
        if h % factor or w % factor:
            raise ValueError(
                f"`{name}` is {h}x{w} px, not on the latent grid: both sides must be multiples of {factor}."
            )
        if h > height:
            raise ValueError(f"`{name}` is {h} px high, taller than the panorama (height={height}).")
        if w > width:
            raise ValueError(f"`{name}` is {w} px wide, wider than the panorama (width={width}).")
        if isinstance(pos, str):
            if pos not in IMAGE_POSITIONS:
                raise ValueError(f"`image_position` {pos!r} must be an int (px) or one of {IMAGE_POSITIONS}.")
            left = {"left": 0, "center": (width - w) // 2 // factor * factor, "right": width - w}[pos]
        elif isinstance(pos, (int, np.integer)) and not isinstance(pos, bool):
            left = int(pos)
            if left % factor or not 0 <= left <= width - w:
                raise ValueError(
                    f"`image_position` {left} px for `{name}` ({w} px wide) must be a multiple of {factor} in "
                    f"[0, {width - w}] (the image inside the panorama width {width})."
                )
        else:
            raise ValueError(f"`image_position` {pos!r} must be an int (px) or one of {IMAGE_POSITIONS}.")
        placed.append(PlacedImage(pixels, (height - h) // 2 // factor * factor, left))
    spans = sorted((p.left, p.left + p.size[1], k) for k, p in enumerate(placed))
    for (a0, a1, i), (b0, b1, j) in zip(spans, spans[1:]):
        if b0 < a1:
            raise ValueError(
                f"`image_position`: image {i} (px {a0}..{a1}) and image {j} (px {b0}..{b1}) overlap; images must not."
            )
    return placed


def image_anchors(vae, placed: list[PlacedImage], latent_shape: tuple[int, ...], factor: int, device, dtype):
    """The core's :class:`~cdgs_gen.Anchors` holding each placed image's latents: `(1, 1, h, w)` mask and `(1, C,
    h, w)` values over the panorama's latent (every prompt and candidate keeps the same images)."""
    from cdgs_gen import Anchors

    _, c, lh, lw = latent_shape
    mask = torch.zeros(1, 1, lh, lw, dtype=torch.bool, device=device)
    values = torch.zeros(1, c, lh, lw, dtype=dtype, device=device)
    for image in placed:
        z = vae_encode(vae, image.pixels)
        top, left = image.top // factor, image.left // factor
        rows, cols = z.shape[-2:]
        values[..., top : top + rows, left : left + cols] = z.to(device, dtype)
        mask[..., top : top + rows, left : left + cols] = True
    return Anchors(mask=mask, values=values)


class CDGSPanoramaMixin(CDGSPipelineMixin):
    """The panorama body both panorama pipelines run: their ``__call__`` encodes the prompts (each its own way) and
    hands the per-row conditioning, the UNet's extra keywords and the VAE decode to :meth:`_generate_panorama`."""

    _cdgs_methods = PANORAMA_METHODS
    _cdgs_preset = "panorama"
    _cdgs_scheduler = "ddim"  # e.g. for the PNDM that SD 1.x / 2.x checkpoints ship
    _cdgs_outputs = "num_images_per_prompt"

    def _cdgs_defaults(self, args) -> None:
        """The window is the UNet's sample size, the stride half of it; height and width default to one window high
        and four wide (the model's own image size, and a panorama of it)."""
        refuse_ip_adapter(self.unet, args.ip_adapter_image, args.ip_adapter_image_embeds)
        if args.window_size is None:
            args.window_size = default_window_size(self.unet)
        if args.stride is None and isinstance(args.window_size, int):
            args.stride = default_stride(args.window_size)
        if args.height is None and isinstance(args.window_size, int):
            args.height = args.window_size * self.vae_scale_factor
        if args.width is None and isinstance(args.window_size, int):
            args.width = 4 * args.window_size * self.vae_scale_factor

    def _check_cdgs(self, args) -> None:
        """The checks both panorama pipelines add to their parent's; each error names the argument and what is
        allowed (the search knobs are checked once, by :class:`CDGSConfig`)."""
        for name in ("height", "width"):
            value = getattr(args, name)
            if not isinstance(value, int) or value <= 0 or value % self.vae_scale_factor:
                raise ValueError(
                    f"`{name}` must be a positive multiple of the VAE scale factor {self.vae_scale_factor}, got "
                    f"{value!r}."
                )
        window, stride = args.window_size, args.stride
        if not isinstance(window, int) or window < 1:
            raise ValueError(f"`window_size` must be a positive int (latent pixels), got {window!r}.")
        latent_width = args.width // self.vae_scale_factor
        if window > latent_width:
            raise ValueError(
                f"`window_size` {window} latent px is wider than the panorama ({latent_width} latent px = "
                f"width {args.width} / {self.vae_scale_factor}); pass a smaller window_size or a larger width."
            )
        if not isinstance(stride, int) or not 1 <= stride <= window:
            raise ValueError(f"`stride` must be an int in [1, window_size={window}] latent px, got {stride!r}.")
        self._check_batching_and_layout(
            args, PROMPT_LAYOUTS, "places a list of prompts left to right along one panorama"
        )
        if not isinstance(args.guidance_rescale, (int, float)) or not 0 <= args.guidance_rescale <= 1:
            raise ValueError(f"`guidance_rescale` must be in [0, 1], got {args.guidance_rescale!r}.")
        if args.decode_mode not in DECODE_MODES:
            raise ValueError(f"`decode_mode` must be one of {DECODE_MODES}, got {args.decode_mode!r}.")
        if not isinstance(args.sync_weight, (int, float)) or not (
            math.isfinite(args.sync_weight) and args.sync_weight >= 0
        ):
            raise ValueError(f"`sync_weight` must be a number >= 0, got {args.sync_weight!r}.")
        if not isinstance(args.sync_decay, (int, float)) or not 0 < args.sync_decay <= 1:
            raise ValueError(f"`sync_decay` must be in (0, 1], got {args.sync_decay!r}.")
        if not isinstance(args.sync_steps, int) or args.sync_steps < 0:
            raise ValueError(f"`sync_steps` must be an int >= 0, got {args.sync_steps!r}.")
        check_scheduler_supported(self.scheduler)
        # validated and converted once per call; the body reads them back
        args.placed_images = place_images(
            args.image, args.image_position, args.height, args.width, self.vae_scale_factor
        )
        batch = prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "width")
        args.population = batch * args.num_candidates
        channels = self.unet.config.in_channels
        f = self.vae_scale_factor
        self._check_latents(args, (batch * args.num_candidates, channels, args.height // f, args.width // f))

    def _start_panorama(self, args) -> int:
        """The parent's call state (guidance, rescale, clip skip, attention kwargs) and the prompt batch size."""
        self._guidance_scale = args.guidance_scale
        self._guidance_rescale = args.guidance_rescale
        self._clip_skip = args.clip_skip
        self._cross_attention_kwargs = args.cross_attention_kwargs
        self._denoising_end = None  # SDXL's; not offered (every window denoises to the end)
        self._interrupt = False
        return prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "width")

    def _placement(self, args):
        """Where placed prompts sit for ``prompt_layout="width"`` (None for a batch of prompts)."""
        return (args.window_size, args.width // self.vae_scale_factor) if args.prompt_layout == "width" else None

    def _generate_panorama(
        self,
        args,
        config: CDGSConfig,
        batch_size: int,
        conditioning: RowConditioning,
        unet_kwargs: Callable[[dict], dict],
        decode: Callable[[torch.Tensor], torch.Tensor],
        latent_dtype: torch.dtype,
        callback_names: dict[str, str],
    ):
        """Denoise (the core's search over the panorama's windows) and decode, once the prompts are encoded."""
        device = self._execution_device
        self.scheduler.set_timesteps(args.num_inference_steps, device=device)
        self._num_timesteps = len(self.scheduler.timesteps)
        generator = candidate_generators(args.generator, batch_size, args.num_images_per_prompt, args.num_candidates)
        latents = self.prepare_latents(
            batch_size * args.num_candidates,
            self.unet.config.in_channels,
            args.height,
            args.width,
            latent_dtype,
            device,
            generator,
            args.latents,
        )
        window = args.window_size
        compositor = panorama_compositor(
            latents.shape[-2], latents.shape[-1], window, args.stride, args.circular_padding, args.max_batch_windows
        )
        anchors = None
        if args.placed_images:
            anchors = image_anchors(
                self.vae, args.placed_images, latents.shape, self.vae_scale_factor, device, latents.dtype
            )

        def unet_call(model_in, t, kwargs):
            return self.unet(
                model_in,
                t,
                cross_attention_kwargs=self.cross_attention_kwargs,
                return_dict=False,
                **unet_kwargs(kwargs),
            )[0]

        predictors = self._predictors(args, conditioning, unet_call)
        guidance = None
        if args.method == "syncdiffusion":
            from cdgs_gen.pipelines.syncdiffusion import syncdiffusion_guidance

            guidance = syncdiffusion_guidance(self, args, predictors[0], compositor, decode)
        result = self._run_search(
            args, config, predictors, latents, compositor, conditioning, callback_names, generator, guidance, anchors
        )
        has_nsfw = None
        if args.output_type == "latent":
            image = result.latents
        elif not self._decodes_here(args):
            image = None
        else:
            with torch.no_grad():
                image = decode_panorama(
                    decode,
                    self.vae,
                    result.latents,
                    args.circular_padding,
                    window,
                    args.decode_mode,
                    self.vae_scale_factor,
                )
            if getattr(self, "safety_checker", None) is not None:
                image, has_nsfw = self.run_safety_checker(image, device, latent_dtype)
            if getattr(self, "watermark", None) is not None:  # SDXL's invisible watermark, when installed
                image = self.watermark.apply_watermark(image)
            do_denormalize = [True] * image.shape[0] if has_nsfw is None else [not n for n in has_nsfw]
            image = self.image_processor.postprocess(
                image, output_type=args.output_type, do_denormalize=do_denormalize
            )
        self.maybe_free_model_hooks()
        if not args.return_dict:  # as the parents: (images, nsfw_content_detected); scores stay on the output object
            return image, has_nsfw
        return CDGSPanoramaPipelineOutput(
            images=image,
            scores=result.scores,
            nsfw_content_detected=has_nsfw,
            history=result.history,
            window_evaluations=dict(result.stats.by_phase),
        )


def refuse_ip_adapter(unet, ip_adapter_image, ip_adapter_image_embeds) -> None:
    """IP-Adapter is not offered per window yet: an image (or its embeds) passed, or an adapter loaded into the UNet,
    is a clear error instead of a crash inside the UNet."""
    if ip_adapter_image is not None or ip_adapter_image_embeds is not None:
        raise ValueError(
            "`ip_adapter_image` / `ip_adapter_image_embeds` are not supported by the CDGS panorama pipelines (each "
            "window would need its own image conditioning); pass None."
        )
    if getattr(unet.config, "encoder_hid_dim_type", None) == "ip_image_proj":
        raise ValueError(
            "an IP-Adapter is loaded into the UNet, which the CDGS panorama pipelines do not support; call "
            "`pipe.unload_ip_adapter()` first."
        )


# -- long videos ------------------------------------------------------------------------------------------------------

VIDEO_METHODS = ("multidiffusion", "resample", "cdgs", "spotdiffusion", "sequential")
VIDEO_PROMPT_LAYOUTS = ("batch", "time")
VIDEO_SCHEDULERS = ("CogVideoXDDIMScheduler", "CogVideoXDPMScheduler", "DDIMScheduler")


def video_pixels(video, name: str = "video") -> torch.Tensor:
    """Frames (a list of PIL images / `(H, W, 3)` arrays, an `(F, H, W, 3)` array, or an `(F, 3, H, W)` tensor; in
    [0, 1], uint8 arrays in 0..255) -> `(F, 3, H, W)` float in [-1, 1]."""
    is_stack = (isinstance(video, np.ndarray) and video.ndim == 4) or (
        isinstance(video, torch.Tensor) and video.ndim == 4 and video.shape[1] == 3
    )
    if not (isinstance(video, (list, tuple)) or is_stack):
        described = tuple(video.shape) if hasattr(video, "shape") else type(video).__name__
        raise ValueError(
            f"`{name}` must be a list of frames, an (F, H, W, 3) array or an (F, 3, H, W) tensor, got {described}."
        )
    if len(video) == 0:
        raise ValueError(f"`{name}` has no frames.")
    frames = [image_pixels(frame, f"{name}[{k}]") for k, frame in enumerate(video)]
    if len({tuple(f.shape) for f in frames}) > 1:
        raise ValueError(
            f"`{name}`: every frame must have the same size, got {sorted({f.shape[-2:] for f in frames})}."
        )
    return torch.cat(frames)


@dataclass
class VideoAnchor:
    """Pixel frames `(F, 3, H, W)` in [-1, 1] to encode with the causal VAE, and the latent frames they fix: the
    encoded latents ``take`` (a slice of the encoding) go to latent positions ``start`` onwards."""

    frames: torch.Tensor
    start: int
    take: slice


def place_video_anchors(video, image, keyframes, num_frames: int, height: int, width: int, temporal: int):
    """Validates ``video`` / ``image`` / ``keyframes`` against the output's frames and size; each error names the
    argument. The causal VAE's first-latent rule: latent 0 stands for pixel frame 0 alone, latent k >= 1 for frames
    4k-3..4k (``temporal`` = 4). So ``video`` (the frames to continue) must have 4k+1 frames and fixes latents 0..k;
    ``image`` is a one-frame ``video``; a keyframe at frame 0 fixes latent 0, and one at frame f = 4k (k >= 1)
    fixes latent k, encoded as the image held still over frames 4k-3..4k (a still 4k+1-frame clip whose last latent
    is taken), so the output holds the keyframe for those four frames."""
    if video is not None and image is not None:
        raise ValueError("pass either `video` (frames to continue) or `image` (the first frame), not both.")
    anchors, fixed = [], set()

    def check_size(frames, name):
        if tuple(frames.shape[-2:]) != (height, width):
            raise ValueError(
                f"`{name}` frames are {frames.shape[-2]}x{frames.shape[-1]} px; the video is {height}x{width} "
                "(pass height / width to match, or resize the frames)."
            )

    if image is not None:
        video, video_name = [image], "image"
    else:
        video_name = "video"
    if video is not None:
        frames = video_pixels(video, video_name)
        check_size(frames, video_name)
        count = frames.shape[0]
        if (count - 1) % temporal:
            trimmed = (count - 1) // temporal * temporal + 1
            raise ValueError(
                f"`{video_name}` has {count} frames; the causal VAE needs {temporal}k+1 (1, 5, 9, ...): frame 0 is "
                f"one latent, every later {temporal} frames another. Trim it to {trimmed}."
            )
        if count > num_frames:
            raise ValueError(f"`{video_name}` has {count} frames, more than `num_frames`={num_frames}.")
        latents = (count - 1) // temporal + 1
        anchors.append(VideoAnchor(frames, 0, slice(0, latents)))
        fixed.update(range(latents))
    if keyframes is not None:
        if not isinstance(keyframes, dict) or not keyframes:
            raise ValueError(
                f"`keyframes` must be a non-empty dict of frame index -> image, got {type(keyframes).__name__}."
            )
        for index, frame in sorted(keyframes.items(), key=lambda kv: kv[0] if isinstance(kv[0], int) else -1):
            if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < num_frames:
                raise ValueError(f"`keyframes` index {index!r} must be an int frame in [0, {num_frames - 1}].")
            if index % temporal:
                below = index // temporal * temporal
                raise ValueError(
                    f"`keyframes` frame {index} is not on the latent grid: a keyframe fixes one latent, at frame 0 or "
                    f"a multiple of {temporal} (e.g. {below} or {below + temporal})."
                )
            pixels = image_pixels(frame, f"keyframes[{index}]")
            check_size(pixels, f"keyframes[{index}]")
            k = index // temporal
            if k in fixed:
                raise ValueError(
                    f"`keyframes` frame {index} (latent {k}) is already fixed by `{video_name}` or another keyframe."
                )
            fixed.add(k)
            still = pixels.expand(1 + temporal if k else 1, -1, -1, -1)
            anchors.append(VideoAnchor(still, k, slice(-1, None)))
    return anchors


class CDGSVideoMixin(CDGSPipelineMixin):
    """The long-video pipeline's defaults, checks and anchors (its body is its ``__call__``)."""

    _cdgs_methods = VIDEO_METHODS
    _cdgs_preset = "video"
    _cdgs_scheduler = "cogvideox-ddim"
    _cdgs_outputs = "num_videos_per_prompt"

    def _video_anchors(self, args, latent_shape: tuple[int, ...], device, dtype):
        """The core's :class:`~cdgs_gen.Anchors` over the video's latent frames for ``video`` / ``image`` /
        ``keyframes`` (None without them): each encoded by the causal VAE (the posterior's mode, times the image
        scaling factor, as the parent's image-to-video pipeline does)."""
        from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion_img2img import retrieve_latents

        from cdgs_gen import Anchors

        placed = args.video_anchors  # validated and converted once, by the call's checks
        if not placed:
            return None
        _, f, c, h, w = latent_shape
        mask = torch.zeros(1, f, 1, 1, 1, dtype=torch.bool, device=device)
        values = torch.zeros(1, f, c, h, w, dtype=dtype, device=device)
        for anchor in placed:
            clip = anchor.frames.permute(1, 0, 2, 3)[None].to(self.vae.device, self.vae.dtype)  # (1, 3, F, H, W)
            z = retrieve_latents(self.vae.encode(clip), sample_mode="argmax") * self.vae_scaling_factor_image
            z = z.permute(0, 2, 1, 3, 4)[:, anchor.take]  # (1, F_taken, C, h, w)
            values[:, anchor.start : anchor.start + z.shape[1]] = z.to(device, dtype)
            mask[:, anchor.start : anchor.start + z.shape[1]] = True
        return Anchors(mask=mask, values=values)

    def _check_streaming(self, args, batch: int, placed) -> None:
        """Streaming makes one video, chunk by chunk, from a batch prompt; each error names the argument."""
        if not callable(args.frame_sink):
            raise ValueError(
                f"`frame_sink` must be callable (it receives each chunk's frames), got {args.frame_sink!r}."
            )
        if batch * args.num_videos_per_prompt != 1:
            raise ValueError(
                f"streaming makes one video: one prompt and `num_videos_per_prompt`=1, got {batch} prompt(s) x "
                f"{args.num_videos_per_prompt}."
            )
        if args.prompt_layout != "batch":
            raise ValueError("`prompt_layout`='time' is not offered when streaming (each chunk is placed on its own).")
        if args.latents is not None:
            raise ValueError("`latents` cannot be given when streaming: each chunk draws its own noise.")
        if args.keyframes is not None:
            raise ValueError("`keyframes` are not offered when streaming; `video` / `image` are.")
        chunk = self._stream_chunk(args)
        window = args.window_frames
        if chunk <= window:
            raise ValueError(
                f"`stream_chunk_frames` must give more latent frames than one window ({window}), got {chunk}."
            )
        if placed and placed[0].take.stop >= chunk:
            name = "image" if args.image is not None else "video"
            raise ValueError(
                f"`{name}` fills {placed[0].take.stop} latent frames, not fewer than one stream chunk ({chunk}): pass "
                "a larger `stream_chunk_frames`."
            )

    def _stream_chunk(self, args) -> int:
        """Latent frames per stream chunk: ``stream_chunk_frames`` (pixel frames, 4k+1) or two windows."""
        if args.stream_chunk_frames is None:
            return 2 * args.window_frames
        frames, temporal = args.stream_chunk_frames, self.vae_scale_factor_temporal
        if not isinstance(frames, int) or frames < 1 or (frames - 1) % temporal:
            raise ValueError(f"`stream_chunk_frames` must be of the form {temporal}k+1 pixel frames, got {frames!r}.")
        return (frames - 1) // temporal + 1

    def _stream(self, args, run_chunk, decode, generator, device, dtype):
        """Generates the video in chunks of latent frames with flat memory, handing each chunk's final frames to
        ``args.frame_sink`` as soon as they are final.

        Chunk c covers latent frames [start, start + L) and holds the frames an earlier chunk finished in that range
        as anchors (at least the window overlap, ``window - stride``), so each chunk continues the last; only the
        newly finished latents' frames go out. The causal VAE decodes a chunk from its first latent, and the frames
        of the anchored latents are dropped (so each pixel frame is written once: 1 + 4 (F - 1) in all).
        ``run_chunk(noise, anchors, length)`` runs the search on one chunk and returns the core's result;
        ``decode(z)`` gives `(F, H, W, 3)` frames in [0, 1]. Returns the window evaluations per phase, summed."""
        from cdgs_gen import Anchors

        total = (args.num_frames - 1) // self.vae_scale_factor_temporal + 1
        chunk = self._stream_chunk(args)
        overlap = max(1, args.window_frames - args.stride)
        cfg = self.transformer.config
        carried = None  # the finished latents a next chunk may hold: (1, <= chunk, C, h, w)
        finished, evaluations = 0, {}
        while finished < total:
            start = 0 if finished == 0 else max(0, min(finished - overlap, total - chunk))
            length = min(chunk, total - start)
            noise = self.prepare_latents(
                args.num_candidates,
                cfg.in_channels,
                (length - 1) * self.vae_scale_factor_temporal + 1,
                args.height,
                args.width,
                dtype,
                device,
                generator,
                None,
            )
            anchors = None
            held = finished - start
            if held > 0:
                mask = torch.zeros(1, length, 1, 1, 1, dtype=torch.bool, device=device)
                mask[:, :held] = True
                values = torch.zeros(1, length, *noise.shape[2:], dtype=dtype, device=device)
                values[:, :held] = carried[:, carried.shape[1] - held :]
                anchors = Anchors(mask=mask, values=values)
            else:  # the caller's video / image (if any) starts the first chunk
                anchors = self._video_anchors(args, (1, length, *noise.shape[2:]), device, dtype)
            result = run_chunk(noise, anchors, length)
            for phase, count in result.stats.by_phase.items():
                evaluations[phase] = evaluations.get(phase, 0) + count
            best = result.latents[:1].to(dtype)
            if self._decodes_here(args):
                frames = decode(best)  # (1 + 4 (length - 1), H, W, 3)
                drop = 0 if held <= 0 else 1 + self.vae_scale_factor_temporal * (held - 1)
                args.frame_sink(frames[drop:])
            carried = best if carried is None else torch.cat([carried, best[:, held:]], dim=1)[:, -chunk:]
            finished = start + length
            if getattr(self, "_interrupt", False):
                break
        return evaluations

    def native_latent_frames(self) -> int:
        """Latent frames of the model's native clip (13 for 49-frame models), a multiple of ``patch_size_t``."""
        cfg = self.transformer.config
        frames = (cfg.sample_frames - 1) // self.vae_scale_factor_temporal + 1
        p_t = cfg.patch_size_t
        return frames if not p_t else -(-frames // p_t) * p_t

    def _cdgs_defaults(self, args) -> None:
        """The window is the native clip, the stride half of it (rounded up); height and width the model's."""
        cfg = self.transformer.config
        args.height = args.height or cfg.sample_height * self.vae_scale_factor_spatial
        args.width = args.width or cfg.sample_width * self.vae_scale_factor_spatial
        if args.window_frames is None:
            args.window_frames = self.native_latent_frames()
        if args.stride is None and isinstance(args.window_frames, int):
            args.stride = -(-args.window_frames // 2)

    def _check_cdgs(self, args) -> None:
        """4k+1 frames, windows that fit the video and the transformer's temporal patches, layout and weights."""
        temporal = self.vae_scale_factor_temporal
        num_frames = args.num_frames
        if not isinstance(num_frames, int) or num_frames < 1 or (num_frames - 1) % temporal:
            raise ValueError(f"`num_frames` must be of the form {temporal}k+1 (e.g. 49, 97, 349), got {num_frames!r}.")
        latent_frames = (num_frames - 1) // temporal + 1
        window = args.window_frames
        if not isinstance(window, int) or window < 1 or window > latent_frames:
            raise ValueError(
                f"`window_frames` must be an int in [1, {latent_frames}] latent frames (num_frames={num_frames} "
                f"gives {latent_frames}), got {window!r}."
            )
        p_t = self.transformer.config.patch_size_t
        if p_t and window % p_t:
            raise ValueError(
                f"`window_frames` must be a multiple of the transformer's patch_size_t={p_t}, got {window}."
            )
        if not isinstance(args.stride, int) or not 1 <= args.stride <= window:
            raise ValueError(
                f"`stride` must be an int in [1, window_frames={window}] latent frames, got {args.stride!r}."
            )
        self._check_batching_and_layout(args, VIDEO_PROMPT_LAYOUTS, "is a prompt schedule along one video")
        w = args.first_latent_weight
        if not isinstance(w, (int, float)) or not 0 < w <= 1:
            raise ValueError(f"`first_latent_weight` must be in (0, 1], got {w!r}.")
        batch = prompt_batch_size(args.prompt, args.prompt_embeds, args.prompt_layout == "time")
        args.population = batch * args.num_candidates
        cfg = self.transformer.config
        f = self.vae_scale_factor_spatial
        self._check_latents(
            args, (batch * args.num_candidates, latent_frames, cfg.in_channels, args.height // f, args.width // f)
        )
        args.video_anchors = place_video_anchors(
            args.video, args.image, args.keyframes, num_frames, args.height, args.width, self.vae_scale_factor_temporal
        )
        if args.frame_sink is not None:
            self._check_streaming(args, batch, args.video_anchors)
        elif args.stream_chunk_frames is not None:
            raise ValueError("`stream_chunk_frames` only applies when streaming: pass a `frame_sink` too.")
        if type(self.scheduler).__name__ not in VIDEO_SCHEDULERS:
            raise ValueError(
                f"`scheduler` {type(self.scheduler).__name__} is not supported for long videos; supported: "
                f"{', '.join(VIDEO_SCHEDULERS)}."
            )
