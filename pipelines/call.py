"""One call of a CDGS pipeline (:class:`CDGSPipelineMixin`): its arguments, the scheduler swap, the search's
config by the one resolution, the generators, the checks every pipeline shares, and the core's search run with
diffusers' callback, progress and interrupt conventions."""

from __future__ import annotations

import copy
import inspect
import logging
import math
from collections.abc import Callable
from types import SimpleNamespace

import torch
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback

from cdgs_gen import (
    PARALLEL_MODES,
    CDGSConfig,
    ResamplingScheduler,
    SearchGroup,
    SearchHooks,
    SearchResult,
    WindowCompositor,
    check_eta_supported,
    check_scheduler_supported,
    guided_search,
    resolve_search,
)
from cdgs_gen.cost import planned_cost
from cdgs_gen.few_steps import at_steps
from cdgs_gen.pipelines.conditioning import (
    CallbackStepState,
    ModelCaches,
    RowConditioning,
    callback_tensors,
    checkpointed,
    make_cfg_predictor,
    read_back_callback,
)
from cdgs_gen.resampling import SCHEDULER_CHOICES
from cdgs_gen.resolve import SEARCH_KNOBS

logger = logging.getLogger(__name__)


# The choices that keep a flow-matching model's parameterisation (its model predicts a velocity on flow samples).
FLOW_SCHEDULER_CHOICES = ("flow-euler", "unipc")


def is_flow_config(config) -> bool:
    """Whether a scheduler config is a flow-matching one: FlowMatchEuler's (a ``shift``, no beta schedule) or a
    multistep solver on flow sigmas (Wan's UniPC)."""
    config = dict(config)
    return bool(config.get("use_flow_sigmas")) or ("shift" in config and "beta_start" not in config)


def scheduler_from_config(name: str, config) -> object:
    """A supported scheduler built from another scheduler's config (noise schedule, prediction type, timestep spacing
    and offset kept). ``name`` is a key of :data:`SCHEDULER_CHOICES`. DDIM is built with ``clip_sample=False`` unless
    the config says otherwise: the schedulers it replaces (PNDM) never clip, and latents are not in [-1, 1]. A
    flow-matching config becomes ``flow-euler`` or ``unipc`` (on flow sigmas, the shift carried over) only; a diffusion
    config anything but ``flow-euler``."""
    import diffusers

    if name not in SCHEDULER_CHOICES:
        raise ValueError(f"`scheduler` must be one of {tuple(SCHEDULER_CHOICES)}, got {name!r}.")
    cls = getattr(diffusers, SCHEDULER_CHOICES[name])
    overrides = {}
    flow = is_flow_config(config)
    if (flow and name not in FLOW_SCHEDULER_CHOICES) or (not flow and name == "flow-euler"):
        family = "a flow-matching" if flow else "a diffusion (noise-prediction)"
        allowed = FLOW_SCHEDULER_CHOICES if flow else tuple(k for k in SCHEDULER_CHOICES if k != "flow-euler")
        raise ValueError(
            f"`scheduler` {name!r} does not fit {family} model's scheduler config: choose one of {allowed}."
        )
    if flow and name == "unipc":  # Wan's form: UniPC on flow sigmas, the model predicting the velocity
        shift = dict(config).get("shift", dict(config).get("flow_shift", 1.0))
        overrides.update(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=shift)
    if flow and name == "flow-euler":
        overrides["shift"] = dict(config).get("flow_shift", dict(config).get("shift", 1.0))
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


def noise_scale_for_parent(scheduler) -> None:
    """The SD and CogVideoX parents' ``prepare_latents`` multiply the noise by ``scheduler.init_noise_sigma``, which
    FlowMatchEuler does not have (its own pipelines draw the noise unscaled): give it the core's scale of its first
    level (:attr:`ResamplingScheduler.init_noise_scale`, 1 when the schedule starts at ``s = 1``). Call after
    ``set_timesteps``; a scheduler that has the attribute keeps it."""
    if not hasattr(scheduler, "init_noise_sigma"):
        scheduler.init_noise_sigma = ResamplingScheduler(scheduler).init_noise_scale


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


OUTPUT_TYPES = ("pil", "np", "pt", "latent")


INVERSION_GUIDANCE_CHOICES = "None (the call's guidance_scale), 'sampling', or a number >= 0"


def call_arguments(frame_locals: dict) -> SimpleNamespace:
    """A call's own arguments by the names of its signature (``locals()`` at the top of ``__call__``), so that the
    shared code reads every knob where the user set it and none is forwarded by hand."""
    return SimpleNamespace(**{k: v for k, v in frame_locals.items() if k not in ("self", "__class__")})


def blend_positions(blend, step: int, unit: str, extents: list[int], config: CDGSConfig) -> int:
    """``anchor_blend`` (``unit``: px or frames, ``step`` of them per latent position) as latent positions, refused in
    one line when out of range: an int >= 0 on the latent grid, with anchors to blend (``extents``: each anchor's
    latent size across the borders it may have), each keeping an exact core, and a composition that re-renders."""
    if not isinstance(blend, int) or isinstance(blend, bool) or blend < 0 or blend % step:
        raise ValueError(
            f"`anchor_blend` must be an int >= 0 {unit}, a multiple of {step} (one latent position), got {blend!r}."
        )
    if blend == 0:
        return 0
    if not extents:
        raise ValueError(f"`anchor_blend`={blend} was given without an anchor to blend (pass `image` / `video`).")
    most = (min(extents) - 1) // 2 * step  # both borders blended, one latent position still exact
    if blend > most:
        raise ValueError(
            f"`anchor_blend` {blend} {unit} must be at most {most} here: the smallest anchor is {min(extents) * step} "
            f"{unit} across, and blending it from both sides must leave part of it exact."
        )
    if config.effective_composition == "sequential" and config.effective_harmonize_from >= 1:
        raise ValueError(
            f"`anchor_blend` is re-rendered by a parallel composition; method={config.method!r} without a "
            "harmonisation pass holds every anchored position: use the default method, or anchor_blend=0."
        )
    return blend // step


class ResolvedCall(SimpleNamespace):
    """A call once :meth:`CDGSPipelineMixin._begin_call` has resolved it: every argument of the signature with its
    default filled, plus what the call derived (``population``, the anchors, ``search_group``). Read-only: the
    bodies read it and nothing writes into it."""

    def __setattr__(self, name, value):
        raise AttributeError(f"a resolved call is read-only: `{name}` cannot be set after _begin_call")


class CDGSPipelineMixin:
    """What every CDGS pipeline adds to its diffusers parent.

    A subclass sets ``_cdgs_methods`` (the ``method`` values it offers), ``_cdgs_preset`` (the
    :meth:`CDGSConfig.preset` its defaults come from), ``_cdgs_scheduler`` (the scheduler built when the loaded one
    cannot be resampled with) and ``_cdgs_outputs`` (the name of its outputs-per-prompt argument), and implements
    ``_cdgs_defaults(args)`` (fills the geometry a call left None), ``_check_cdgs(args)`` (its own checks, run
    by ``check_inputs(cdgs=args)``; they only read) and ``_prepare_cdgs(args) -> dict`` (what the call derives once
    its inputs are checked: ``population`` and the anchors).
    """

    _guidance_offset = 0  # the CFG weight is guidance_scale + this (1 on Z-Image: its guidance is pos + s (pos - neg))
    _guidance_scale_optional = False  # guidance_scale may be None (Qwen-Image's: for a guidance embedding it lacks)
    # (guided, text_branch) -> the guided output a family's parent returns (None: the CFG combination as it is)
    _renormalize_guided = None
    # why a family takes a batch of prompts only (None: placed prompts / prompt schedules are offered)
    _batch_prompts_only: str | None = None
    _cdgs_methods: tuple[str, ...] = ()
    _cdgs_preset: str = "panorama"
    _cdgs_scheduler: str = "ddim"
    _cdgs_outputs: str = "num_images_per_prompt"

    # -- arguments -----------------------------------------------------------------------------------------------
    def _begin_call(self, frame_locals: dict) -> tuple[ResolvedCall, CDGSConfig]:
        """Everything a call does before it encodes its prompts, in order: the scheduler swap, the search config
        (the one resolution), the geometry defaults, every input check (``check_inputs``, the parent's included;
        checks only read), then the inputs prepared once (``_prepare_cdgs``: population, anchors) and the process
        group. Returns the call, read-only, and its config."""
        args = call_arguments(frame_locals)
        callback = args.callback_on_step_end
        if isinstance(callback, (PipelineCallback, MultiPipelineCallbacks)):
            args.callback_on_step_end_tensor_inputs = callback.tensor_inputs
        args.callback_on_step_end_tensor_inputs = args.callback_on_step_end_tensor_inputs or ["latents"]
        ensure_supported_scheduler(self, self._cdgs_scheduler)
        self._check_call_numbers(args)
        self._cdgs_defaults(args)
        # the parent's own input errors first (its check_inputs, and what its __call__ checks before any work), as a
        # diffusers user and diffusers' tests expect; then the search's and the composition's
        self._parent_check_inputs(args)
        self._check_as_the_parent_call(args)
        config = self._search_config(args)
        if self._cdgs_num_windows(args) == 1:  # nothing to compose: the default is the parent's sampler
            config = config.at_one_window()
            args.num_candidates = config.population
        elif (timed := at_steps(config, args.num_inference_steps)) is not config and self._schedule_fits(args, timed):
            # the default on this schedule (cdgs_gen.few_steps): the one-level score, and below 24 steps its grid,
            # population and pass
            config, args.num_candidates = timed, timed.population
        self.check_inputs(cdgs=args)
        try:
            self._check_schedule_fits(args, config)
        except ValueError as error:
            few = config.at_few_steps()
            if few is config:  # a population or method the caller chose: refused, with the reason
                raise
            config, args.num_candidates = few, few.population
            levels = str(error).split("; ", 1)[-1].split(": use", 1)[0]  # "this schedule of 2 steps has 1 ..."
            logger.warning(
                f"CDGS: {args.num_inference_steps} steps are too few for the curvature score, which needs 2 inversion "
                f"levels ({levels}): the default runs one candidate per output, nothing pruned or ranked."
            )
        for name, signature in (("callback_on_estimate", "(pipe, i, x0)"), ("callback_on_prune", "(pipe, record)")):
            hook = getattr(args, name)
            if hook is not None and not callable(hook):
                raise ValueError(f"`{name}` must be None or a callable {signature}, got {type(hook).__name__}.")
        prepared = self._prepare_cdgs(args)
        step, unit = self._anchor_blend_unit()  # px or frames per latent position
        prepared["blend_positions"] = blend_positions(
            getattr(args, "anchor_blend", 0), step, unit, prepared.pop("anchor_extents", []), config
        )
        search_group = self._search_group(args, prepared["population"])
        return ResolvedCall(**vars(args), **prepared, search_group=search_group), config

    def check_inputs(self, *args, cdgs=None, **kwargs):
        """The diffusers parent's ``check_inputs``, its signature unchanged; given ``cdgs`` (a call's resolved
        arguments) the CDGS checks instead: :meth:`_check_cdgs`, the body's and the family's (checks only read)."""
        if cdgs is not None:
            return self._check_cdgs(cdgs)
        parent = getattr(super(), "check_inputs", None)  # Z-Image's parent has none: its __call__ checks
        if parent is not None:
            parent(*args, **kwargs)

    def _parent_check_inputs(self, args) -> None:
        """The parent's ``check_inputs`` on the call's arguments, each by the name the parent gives it."""
        parent = getattr(super(), "check_inputs", None)  # bound: its parameters are the parent's names
        if parent is not None:
            parent(**{n: getattr(args, n, None) for n in inspect.signature(parent).parameters})

    def _check_cdgs(self, args) -> None:
        """The CDGS checks of a call (a body adds its own, a family its own on top, each calling ``super()``)."""

    def _start_call_state(self, args) -> None:
        """The call state the parents keep on the pipeline (read by their properties, callbacks and cache hooks)."""
        self._guidance_scale = args.guidance_scale
        for name in ("attention_kwargs", "joint_attention_kwargs"):  # the family's (its parent's) name for them
            if hasattr(args, name):
                setattr(self, f"_{name}", getattr(args, name))
        self._current_timestep = None
        self._interrupt = False

    def _check_callback_names(self, args) -> None:
        """The parents' refusal of step-end callback names they do not offer, in their words (for a family whose
        parent's ``check_inputs`` does not make it)."""
        names = args.callback_on_step_end_tensor_inputs or []
        if any(n not in self._callback_tensor_inputs for n in names):
            raise ValueError(
                f"`callback_on_step_end_tensor_inputs` has to be in {self._callback_tensor_inputs}, but found "
                f"{[n for n in names if n not in self._callback_tensor_inputs]}"
            )

    def _check_as_the_parent_call(self, args) -> None:
        """What the parent's ``__call__`` refuses before any work beyond its ``check_inputs`` (a family with such a
        check overrides this)."""

    def _search_group(self, args, population: int) -> SearchGroup | None:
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
        group.check_population(population)
        return group

    @staticmethod
    def _decodes_here(args) -> bool:
        """Whether this process decodes the result: always alone, process 0 only in a parallel call."""
        return args.search_group is None or args.search_group.is_main

    def validate_call(self, **kwargs) -> CDGSConfig:
        """Runs every check a call with these keyword arguments would run, without encoding or generating anything
        (the CLI checks a whole prompt file before its first item). Returns the call's search config."""
        return self.resolve_call(**kwargs)[1]

    def resolve_call(self, **kwargs) -> tuple[ResolvedCall, CDGSConfig]:
        """As :meth:`validate_call`, returning the resolved call too (every argument with its default and the
        geometry filled in: window, stride, size), e.g. to print the window plan of a call before making it."""
        bound = inspect.signature(self.__call__).bind(**kwargs)
        bound.apply_defaults()
        return self._begin_call(dict(bound.arguments))

    def _search_config(self, args: SimpleNamespace) -> CDGSConfig:
        """The call's config by the one resolution (:func:`cdgs_gen.resolve_search`: the call's arguments over
        ``search`` over the pipeline's preset; a flat knob that would have no effect is refused). ``args.method`` and
        ``args.num_candidates`` are resolved in place."""
        g = args.inversion_guidance_scale
        if not (g is None or g == "sampling" or (isinstance(g, (int, float)) and not isinstance(g, bool) and g >= 0)):
            raise ValueError(f"`inversion_guidance_scale` must be {INVERSION_GUIDANCE_CHOICES}, got {g!r}.")
        resolved = resolve_search(
            args.search,
            method=args.method,
            num_candidates=args.num_candidates,
            num_outputs=getattr(args, self._cdgs_outputs),  # validated with the rest, by CDGSConfig (num_outputs)
            knobs={k: getattr(args, k) for k in SEARCH_KNOBS + ("eta", "return_history")},
            preset=self._cdgs_preset,
            methods=self._cdgs_methods,
            outputs_name=self._cdgs_outputs,
        )
        config = resolved.config
        args.method, args.num_candidates = resolved.method, config.population
        setattr(args, self._cdgs_outputs, config.num_outputs)
        check_eta_supported(self.scheduler, config.eta)
        return config

    def _cdgs_num_windows(self, args) -> int | None:
        """How many windows the call's plan has, once the geometry defaults are filled (None where the geometry is
        not valid yet: the checks that follow refuse it)."""
        return None

    def _check_schedule_fits(self, args, config: CDGSConfig) -> None:
        """A schedule too short for the curvature score is refused before any work (not at the first prune)."""
        searches = (
            config.method == "cdgs" and config.prune_score == "curvature" and config.num_elites < config.population
        )
        if config.scores_final() or searches:
            # the curvature needs two inversion levels with abar > 0: a too-short schedule is refused here, not at
            # the first prune (CogVideoX's zero-terminal-SNR first level does not count)
            from cdgs_gen.population import inversion_levels

            probe = copy.deepcopy(self.scheduler)
            self._set_schedule(probe, args.num_inference_steps, args)
            try:
                inversion_levels(ResamplingScheduler(probe), config)
            except ValueError as error:
                raise ValueError(f"`num_inference_steps`={args.num_inference_steps}: {error}") from None

    def _schedule_fits(self, args, config: CDGSConfig) -> bool:
        """Whether :meth:`_check_schedule_fits` lets ``config`` run (a one- or two-step schedule may have no level
        to score at: the default then falls back as :meth:`CDGSConfig.at_few_steps` says)."""
        try:
            self._check_schedule_fits(args, config)
        except ValueError:
            return False
        return True

    def _set_schedule(self, scheduler, num_inference_steps: int, args, device=None) -> None:
        """Sets ``scheduler``'s timesteps as the parent does (a pipeline whose schedule depends on the call, such as
        a flow backbone's shift for the window's length, overrides this)."""
        scheduler.set_timesteps(num_inference_steps, device=device)

    def _check_call_numbers(self, args) -> None:
        """What every call takes: a positive step count, a finite guidance scale, a known output type."""
        steps = args.num_inference_steps
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise ValueError(f"`num_inference_steps` must be an int >= 1, got {steps!r}.")
        g = args.guidance_scale
        if g is None and self._guidance_scale_optional:
            pass
        elif not isinstance(g, (int, float)) or isinstance(g, bool) or not math.isfinite(g):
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
        if self._batch_prompts_only is not None and args.prompt_layout != layouts[0]:
            raise ValueError(f"`prompt_layout` must be {layouts[0]!r} {self._batch_prompts_only}")
        prompt = args.prompt
        if args.prompt_layout != layouts[0] and not (
            isinstance(prompt, (list, tuple)) and len(prompt) >= 1 and all(isinstance(p, str) for p in prompt)
        ):
            raise ValueError(
                f"`prompt_layout={args.prompt_layout!r}` {placed_meaning}; `prompt` must be a non-empty list of str, "
                f"got {prompt!r}."
            )

    # -- the search ----------------------------------------------------------------------------------------------
    def _predictors(
        self,
        args,
        conditioning: RowConditioning,
        model_call: Callable,
        use_cfg: bool | None = None,
        scale_at=None,
        score_scale: float | None = None,
    ):
        """The sampling predictor and the scoring one. Scores (prunes and the final ranking) are measured at one
        guidance scale for the whole call: ``inversion_guidance_scale`` (default the call's ``guidance_scale``), so a
        dynamic CFG schedule or a step-end callback that changes the sampling scale does not change the field the
        candidates are ranked in; ``"sampling"`` scores with whatever scale the sampler has at that moment.
        Returns ``(predict, score_predict, caches)``: the model's cache hooks (:class:`ModelCaches`) keep a state per
        row group for sampling and compute the scores in full. ``scale_at(t)``: the sampling scale by level (dynamic
        CFG), computed in the predictor. ``score_scale``: the scores' scale when ``inversion_guidance_scale`` is None
        (default the call's ``guidance_scale``)."""
        caches = ModelCaches(getattr(self, "transformer", None) or getattr(self, "unet", None))
        family_call = model_call

        def model_call(model_in, t, kw):  # the family's call, with the level it is asked at recorded first
            # the cache hooks' `current_timestep_callback` (lambda: pipe.current_timestep) sees the level of this very
            # call, the scores' included
            self._current_timestep = t
            if torch.is_grad_enabled():  # reconstruction guidance differentiates the call: keep its memory bounded
                with checkpointed(caches.model):
                    return family_call(model_in, t, kw)
            return family_call(model_in, t, kw)

        predict = make_cfg_predictor(self, conditioning, model_call, use_cfg=use_cfg, caches=caches, scale_at=scale_at)
        g = args.inversion_guidance_scale
        if g == "sampling":
            score = make_cfg_predictor(
                self, conditioning, model_call, use_cfg, caches=caches, fresh_cache=True, scale_at=scale_at
            )
            return predict, score, caches
        # a family whose guidance_scale s means the CFG weight s + offset (Z-Image: pos + s (pos - neg)) scores there
        offset = self._guidance_offset
        default = args.guidance_scale + offset if score_scale is None else score_scale
        scale = float(default if g is None else g + offset)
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
        step_scale=None,
    ) -> SearchResult:
        """The core's search with diffusers' conventions: ``callback_on_step_end`` sees the parent's tensors (and
        what it returns is read back), the pipeline's progress bar, ``pipe._interrupt`` stops the loop."""
        callback = args.callback_on_step_end
        tensor_inputs = args.callback_on_step_end_tensor_inputs
        per_step = CallbackStepState(self, conditioning)

        def step_callback(i, t, current):
            if callback is None:
                return None
            if step_scale is not None:  # what the parent shows its callback: the scale of this step (dynamic CFG)
                self._guidance_scale = step_scale(i)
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
        if logger.isEnabledFor(logging.INFO):  # the price before the work (cdgs-gen shows this line per item)
            cost = planned_cost(self.scheduler, compositor, config, latents.shape[1:], anchors)
            logger.info("CDGS %s", cost.describe(args.method), extra={"cdgs_cost": cost})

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
            score_predict=score_predict,
            group=args.search_group,
            hooks=SearchHooks(
                step_callback=step_callback,
                progress_bar=progress,
                guidance=guidance,
                interrupt=lambda: bool(getattr(self, "_interrupt", False)),
                estimate_callback=None if args.callback_on_estimate is None else self._estimates(args),
                prune_callback=None if args.callback_on_prune is None else (lambda r: args.callback_on_prune(self, r)),
                schedule_start_callback=schedule_started,
            ),
        )

    def _estimates(self, args):
        """``callback_on_estimate(pipe, i, x0)`` as the core's estimate hook."""
        return lambda i, x0: args.callback_on_estimate(self, i, x0)
