"""Per-row text conditioning and the classifier-free-guidance window predictor, shared by every CDGS pipeline.

The core hands the predictor a batch of windows with their :class:`~cdgs_gen.WindowRows`; a row's candidate says
which prompt it belongs to, and its window position says which placed prompt(s) it sees. Absolute imports only.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import torch
from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion import rescale_noise_cfg

from cdgs_gen import CDGSConfig, WindowRows, check_scheduler_supported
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


def callback_tensors(conditioning: RowConditioning, names: dict[str, str]) -> dict:
    """The tensors a ``callback_on_step_end`` sees, in the parents' layout: ``names`` maps a callback name to a
    conditioning key; names starting with ``negative_`` are the unconditional tensor alone, the others are
    ``cat([negative, positive])`` while classifier-free guidance runs (diffusers' loop variables), else positive."""
    out = {}
    for name, key in names.items():
        negative = None if conditioning.negative is None else conditioning.negative[key]
        if name.startswith("negative_"):
            out[name] = negative
        else:
            positive = conditioning.tensors[key]
            out[name] = positive if negative is None else torch.cat([negative, positive])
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


def make_cfg_predictor(pipe, conditioning: RowConditioning, model_call: Callable, use_cfg: bool | None = None):
    """The window denoiser for the core: the model on both CFG branches of every row, paired explicitly.

    ``model_call(model_input, t, per_row_tensors) -> output`` runs the denoiser (UNet or transformer). The guidance
    scale (and ``guidance_rescale`` where the pipeline has it) is read from the pipeline at every call, so a step-end
    callback or a dynamic schedule may change it. ``use_cfg`` fixes whether both branches run; by default the
    pipeline's ``do_classifier_free_guidance`` decides at every call.
    """

    def cfg_on() -> bool:
        return pipe.do_classifier_free_guidance if use_cfg is None else use_cfg

    def predict(windows: torch.Tensor, t: torch.Tensor, rows: WindowRows) -> torch.Tensor:
        cond, uncond = conditioning(rows)
        if cfg_on():
            both = {k: torch.cat([uncond[k], cond[k]]) for k in cond}
            out = model_call(torch.cat([windows, windows]), t, both)
        else:
            out = model_call(windows, t, cond)
        if not cfg_on():
            return out
        out_uncond, out_text = out.chunk(2)
        guided = out_uncond + pipe.guidance_scale * (out_text - out_uncond)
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


def resolve_method(
    method: str | None, num_candidates: int | None, num_outputs: int, search: CDGSConfig | None, preset: str
) -> tuple[str, int]:
    """The pipeline method and population size a call asks for, before its inputs are checked.

    ``method=None`` takes ``search.method`` (or ``"cdgs"``); ``num_candidates=None`` takes ``search.num_candidates``,
    the preset's default for cdgs, or one candidate per output for the baselines.
    """
    if search is not None and not isinstance(search, CDGSConfig):
        raise ValueError(f"`search` must be a cdgs_gen.CDGSConfig or None, got {type(search).__name__}.")
    if method is None:
        method = search.method if search is not None else "cdgs"
    if num_candidates is None:
        if search is not None:
            num_candidates = search.num_candidates
        elif method == "cdgs":
            num_candidates = CDGSConfig.preset(preset).num_candidates
        else:
            num_candidates = num_outputs
    return method, num_candidates


def search_config(method: str, search: CDGSConfig | None = None, preset: str = "panorama", **knobs) -> CDGSConfig:
    """The core's config for a pipeline call: ``search`` (or the preset's defaults) with every flat knob the caller
    set (not None) on top; validated once, in :class:`CDGSConfig`. SyncDiffusion is multidiffusion plus its own
    guidance hook."""
    base = search if search is not None else CDGSConfig.preset(preset)
    knobs = {k: v for k, v in knobs.items() if v is not None}
    return base.replace(method="multidiffusion" if method == "syncdiffusion" else method, **knobs)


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
