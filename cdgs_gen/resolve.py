"""The search's one resolution (:func:`resolve_search`): the pipelines, ``cdgs-gen`` and the page all turn
``method``, ``num_candidates``, ``search``, a preset and the flat knobs into a :class:`~cdgs_gen.config.CDGSConfig`
here, with one precedence, and refuse a knob that would have no effect.

Precedence (highest first):

1. the call's own arguments: ``method``, ``num_candidates``, the flat knobs (``elite_fraction``, ``max_resample``,
   ``exploration_end``, ``pruning_end``, ``inversion_fraction``, ``eta``, ``return_history``) and the outputs per
   prompt (``num_images_per_prompt`` / ``num_videos_per_prompt``, when other than 1);
2. ``search`` (a :class:`CDGSConfig`; the CLI's ``--preset`` and ``--search key=value`` build one);
3. the pipeline's preset (``CDGSConfig.panorama()`` / ``CDGSConfig.video()``).

``num_candidates`` left None everywhere is the method's default population (:attr:`CDGSConfig.population`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, fields

from .config import METHODS, PRESETS, CDGSConfig

# -- one resolution ---------------------------------------------------------------------------------------------------

# The flat knobs every pipeline takes (diffusers style): None keeps ``search``'s value (or the preset's).
SEARCH_KNOBS = ("elite_fraction", "max_resample", "exploration_end", "pruning_end", "inversion_fraction")


def knob_inaction(config: CDGSConfig, name: str) -> str | None:
    """Why knob ``name`` has no effect under ``config`` and which setting would make it act; None if it acts.

    | knob | acts under |
    |---|---|
    | ``elite_fraction`` | ``method="cdgs"`` (every composition: it sets K, the survivors of a prune) |
    | ``exploration_end``, ``pruning_end`` | ``method="cdgs"`` on a parallel composition (``"overlap"``, ``"spot"``) |
    | ``max_resample`` | ``"resample"``, ``"cdgs"`` and ``"sequential"`` (U per step; one for the other methods) |
    | ``inversion_fraction`` | ``inversion_steps=None`` and a curvature score (cdgs' prunes or a final ranking) |
    """
    method, composition = config.method, config.effective_composition
    if name == "elite_fraction" and method != "cdgs":
        return f"method={method!r} never prunes; method='cdgs' prunes to K = elite_fraction x B"
    if name in ("exploration_end", "pruning_end"):
        if method != "cdgs":
            return f"method={method!r} never prunes; method='cdgs' with composition='overlap' prunes in that window"
        if composition == "sequential":
            return (
                "the sequential composition prunes after every prune_every-th window, not in a window of the "
                "schedule's progress; composition='overlap' (or --preset paper_panorama) makes it act"
            )
    if name == "max_resample" and method in ("multidiffusion", "spotdiffusion", "syncdiffusion"):
        return f"method={method!r} takes one step per level; method='resample' or 'cdgs' resamples"
    if name == "inversion_fraction":
        if config.inversion_steps is not None:
            return (
                f"inversion_steps={config.inversion_steps} fixes the inversion length; search=CDGSConfig("
                "inversion_steps=None, ...) (or --search inversion_steps=null) makes inversion_fraction act"
            )
        curvature = (method == "cdgs" and config.prune_score == "curvature") or config.scores_final()
        if not curvature:
            return "nothing is scored by curvature here; method='cdgs' or more candidates than outputs scores"
    return None


def check_knobs_act(config: CDGSConfig, given: Mapping[str, object], how: str = "`{name}`={value!r}") -> None:
    """A ValueError for the first knob in ``given`` (name -> value, what the caller set) that has no effect under
    ``config``, naming it (as ``how`` formats it) and the setting that would make it act."""
    for name, value in given.items():
        reason = knob_inaction(config, name)
        if reason is not None:
            raise ValueError(f"{how.format(name=name, value=value)} has no effect: {reason}.")


@dataclass(frozen=True)
class ResolvedSearch:
    """What a call runs: the config, and the method by the caller's name for it."""

    method: str
    config: CDGSConfig


def resolve_search(
    search: CDGSConfig | None = None,
    *,
    method: str | None = None,
    num_candidates: int | None = None,
    num_outputs: int = 1,
    knobs: Mapping[str, object] | None = None,
    preset: str = "panorama",
    methods: tuple[str, ...] = METHODS,
    outputs_name: str = "num_outputs",
) -> ResolvedSearch:
    """The one resolution (the module docstring has the precedence). ``knobs`` are the flat knobs the caller set
    (None values are ignored); each must act under the resolved config. ``num_outputs`` other than 1 must agree
    with a ``search`` that sets its own; the outputs are never overwritten silently."""
    if search is not None and not isinstance(search, CDGSConfig):
        raise ValueError(f"`search` must be a cdgs_gen.CDGSConfig or None, got {type(search).__name__}.")
    base = search if search is not None else CDGSConfig.preset(preset)
    method = method if method is not None else base.method
    if method not in methods:
        raise ValueError(f"`method` must be one of {methods}, got {method!r}.")
    outputs = num_outputs
    if search is not None and search.num_outputs != 1:
        if num_outputs not in (1, search.num_outputs):
            raise ValueError(
                f"`{outputs_name}`={num_outputs!r} and `search.num_outputs`={search.num_outputs} disagree; set one."
            )
        outputs = search.num_outputs
    given = {k: v for k, v in (knobs or {}).items() if v is not None}
    changes = dict(given, method=method, num_outputs=outputs)
    if num_candidates is not None:
        changes["num_candidates"] = num_candidates
    config = base.replace(**changes)
    check_knobs_act(config, {k: v for k, v in given.items() if k in SEARCH_KNOBS})
    return ResolvedSearch(method, config)


def _field_value(name: str, text: str):
    """``--search key=value``'s value: JSON (numbers, true/false, null, lists, quoted strings) or a bare string."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if name == "resample_between" and isinstance(value, list):
        value = tuple(value)
    return value


def search_from_options(preset: str | None = None, fields_given: Mapping[str, object] | None = None) -> CDGSConfig:
    """The config ``--preset NAME`` and ``--search key=value`` (or a jsonl ``search`` object) describe: the preset
    (default: none, the dataclass defaults) with the given fields on top. Values that are strings are read as JSON
    first (``--search inversion_steps=null``); an unknown field is a ValueError naming it and the known ones."""
    known = {f.name: f for f in fields(CDGSConfig)}
    given = {}
    for name, value in (fields_given or {}).items():
        if name not in known:
            raise ValueError(f"`search` has no field {name!r}; the fields are {tuple(known)}.")
        given[name] = _field_value(name, value) if isinstance(value, str) else value
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"`preset` must be one of {PRESETS}, got {preset!r}.")
        return CDGSConfig.preset(preset, **given)
    return CDGSConfig(**given)


def explicit_fields(config: CDGSConfig) -> dict:
    """The fields of ``config`` that differ from the dataclass defaults (a callable schedule as ``"custom"``): what
    a manifest records of a search so that the item's key changes exactly when the search does."""
    out = {}
    for f in fields(config):
        value = getattr(config, f.name)
        default = f.default if f.default is not MISSING else None
        if value != default:
            out[f.name] = "custom" if callable(value) else (list(value) if isinstance(value, tuple) else value)
    return out
