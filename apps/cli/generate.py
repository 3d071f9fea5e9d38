"""One item from arguments to file: the call's keyword arguments, the item's key (what makes it), the per-item checks
and the generation itself."""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import time
from pathlib import Path

from cdgs_gen.config import METHODS_BY_KIND, CDGSConfig
from cdgs_gen.resolve import SEARCH_KNOBS, check_knobs_act, explicit_fields, resolve_search, search_from_options

from .errors import CLIError
from .loading import check_memory
from .processes import crash_point, process_rank, world_size
from .prompts import ANCHOR_KEYS, Item, anchor_kwargs
from .store import atomic_path

PANORAMA_METHODS = METHODS_BY_KIND["panorama"]


VIDEO_METHODS = METHODS_BY_KIND["video"]


def search_pairs(pairs: list[str]) -> dict:
    """``--search KEY=VALUE`` flags -> {key: value text} (the values are read as JSON by the resolution)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise CLIError(f"--search must look like KEY=VALUE (a CDGSConfig field), got {pair!r}.")
        out[key.strip()] = value.strip()
    return out


def resolve_item(kind: str, item: Item) -> None:
    """An item's method and population by the one resolution (:func:`cdgs_gen.resolve_search`, as the pipelines
    resolve them), with its ``--preset`` / ``--search`` (or jsonl ``preset`` / ``search``) as the search; a search
    field that would have no effect is refused, naming the item. The item keeps its search as the fields that differ
    from the defaults, which its key and manifest line record."""
    a = item.args
    preset, pairs = a.get("preset"), a.get("search") or {}
    try:
        search = search_from_options(preset, pairs) if preset is not None or pairs else None
        resolved = resolve_search(
            search,
            method=a.get("method"),
            num_candidates=a.get("num_candidates"),
            preset=kind,
            methods=METHODS_BY_KIND[kind],
        )
        given = {k: getattr(search, k) for k in pairs if k in SEARCH_KNOBS}
        check_knobs_act(resolved.config, given, how="--search {name}={value!r}")
    except ValueError as error:
        raise CLIError(f"item {item.id}: {error}") from None
    a["method"], a["num_candidates"] = resolved.method, resolved.config.population
    if search is not None:
        a["search"] = explicit_fields(search)


def call_search(kw: dict) -> dict:
    """The pipeline's keyword arguments from an item's (JSON-able) ones: its search fields as a CDGSConfig."""
    if "search" not in kw:
        return kw
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in kw["search"].items()}
    return {**kw, "search": CDGSConfig(**fields)}


def item_key(kind: str, item: Item, kw: dict, model_id: str, revision, scheduler: str) -> str:
    """What makes an item's output: prompt, seed and every generation argument, model, revision and scheduler."""
    what = {
        "kind": kind,
        "prompt": item.prompt,
        "seed": item.seed,
        "arguments": kw,
        "model": model_id,
        "revision": revision,
        "scheduler": scheduler,
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def _call_kwargs(kind: str, item: Item, args: argparse.Namespace) -> dict:
    a = item.args
    kw = {
        "method": a["method"],
        "num_inference_steps": a["num_inference_steps"],
        "guidance_scale": a["guidance_scale"],
        "num_candidates": a["num_candidates"],
        "max_batch_windows": args.max_batch_windows,
    }
    if a.get("negative_prompt"):
        kw["negative_prompt"] = a["negative_prompt"]
    for key in ("stride", "anchor_blend"):
        if a.get(key) is not None:
            kw[key] = a[key]
    if a.get("search"):
        kw["search"] = a["search"]
    if kind == "panorama":
        kw.update(height=a["height"], width=a["width"], circular_padding=args.circular)
    else:
        kw.update(num_frames=a["num_frames"])
        kw.update({k: a[k] for k in ("height", "width") if a.get(k) is not None})
    return kw


def key_arguments(kind: str, item: Item, args: argparse.Namespace) -> dict:
    """What an item's key hashes beyond prompt, seed and model: the pipeline arguments, the anchor files (paths and
    content digests) and, for video, whether it was streamed (a different way to make it)."""
    kw = _call_kwargs(kind, item, args)
    anchors = {k: v for k, v in item.args.items() if k.split("_sha256")[0] in ANCHOR_KEYS[kind]}
    stream = {"stream": True} if kind == "video" and getattr(args, "stream", False) else {}
    return {**kw, **anchors, **stream}


def _validation_sink(frames) -> None:
    """Stands for the streaming writer in the pipeline's checks (a streamed call must have a callable sink)."""


def validate(pipe, kind: str, items: list[Item], args) -> None:
    """Runs each distinct argument set through the pipeline's own checks before any generation, and refuses what
    cannot fit in memory."""
    seen = set()
    for item in items:
        kw = _call_kwargs(kind, item, args)
        key = json.dumps({**kw, **{k: item.args.get(k) for k in ANCHOR_KEYS[kind]}}, sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        streamed = {"frame_sink": _validation_sink} if kind == "video" and args.stream else {}
        temporal = getattr(pipe, "vae_scale_factor_temporal", None)
        frames = kw.get("num_frames")
        if kind == "video" and temporal and isinstance(frames, int) and (frames - 1) % temporal:
            # the pipelines floor such a count as their parents do; a manifest line must name the frames it holds
            example = temporal * 12 + 1
            raise CLIError(
                f"item {item.id}: num_frames must be of the form {temporal}k+1 (e.g. {example}), got {frames}."
            )
        check_memory(pipe, kind, item, kw, args.device, streamed=bool(streamed))
        try:
            pipe.validate_call(
                prompt=item.prompt,
                **call_search(kw),
                **anchor_kwargs(kind, item),
                **streamed,
                parallel=_search_parallel(args),
            )
        except ValueError as error:
            raise CLIError(f"item {item.id}: {error}") from None


def _search_parallel(args) -> str | None:
    """The pipelines' ``parallel`` for ``--parallel``: None when whole items are dealt to processes."""
    return None if args.parallel == "items" or world_size() == 1 else args.parallel


def candidate_seed(seed: int, k: int) -> int:
    """Candidate ``k``'s seed of an item: a 64-bit hash of (seed, k), so no two (seed, k) pairs share a stream
    (``seed * 1000 + k`` collided once a population exceeded 1000)."""
    digest = hashlib.sha256(f"cdgs-gen/{seed}/{k}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def generate_item(pipe, kind: str, item: Item, args, device: str, out: Path, model_id: str, revision) -> dict | None:
    """Generates one item and writes its file; returns its manifest row. Under ``--parallel candidates|windows``
    every process of the group makes the call and process 0 alone writes (the others return None)."""
    import torch

    kw = call_search(_call_kwargs(kind, item, args))
    parallel = _search_parallel(args)
    writes = parallel is None or process_rank() == 0
    b = kw["num_candidates"]
    # one generator per candidate, seeded from the item seed: the same output whatever process runs it
    generators = [torch.Generator("cpu").manual_seed(candidate_seed(item.seed, k)) for k in range(b)]
    start = time.perf_counter()
    anchors = anchor_kwargs(kind, item)
    if not writes:  # a helper process of one parallel generation: its share of the search, no file
        sink = {"frame_sink": _validation_sink} if kind == "video" and args.stream else {}
        pipe(
            prompt=item.prompt, generator=generators, **kw, **anchors, **sink, parallel=parallel, output_type="latent"
        )
        return None
    if kind == "panorama":
        result = pipe(prompt=item.prompt, generator=generators, **kw, **anchors, parallel=parallel)
        final = out / f"{item.id}.png"
        with atomic_path(final) as tmp:
            result.images[0].save(tmp, format="PNG")
            crash_point("partial-written")
    elif args.stream:
        import imageio.v2 as imageio
        import numpy as np

        final = out / f"{item.id}.mp4"
        with atomic_path(final) as tmp:
            # frames go into the file as each chunk is final; the file is renamed only once the video is whole
            writer = imageio.get_writer(str(tmp), fps=args.fps, codec="libx264", macro_block_size=1)
            try:

                def sink(frames):
                    for frame in frames:
                        writer.append_data((np.clip(frame, 0, 1) * 255).round().astype(np.uint8))

                result = pipe(
                    prompt=item.prompt, generator=generators, frame_sink=sink, **kw, **anchors, parallel=parallel
                )
            finally:
                writer.close()
    else:
        from diffusers.utils import export_to_video

        result = pipe(prompt=item.prompt, generator=generators, **kw, **anchors, parallel=parallel)
        final = out / f"{item.id}.mp4"
        with atomic_path(final) as tmp:
            export_to_video(result.frames[0], str(tmp), fps=args.fps)
    seconds = time.perf_counter() - start
    import diffusers
    import transformers

    import cdgs_gen

    crash_point("renamed")
    return {
        "id": item.id,
        "key": item_key(
            kind, item, key_arguments(kind, item, args), model_id, revision, type(pipe.scheduler).__name__
        ),
        "file": final.name,
        "kind": kind,
        "prompt": item.prompt,
        "seed": item.seed,
        "method": kw["method"],
        "arguments": {**item.args, **key_arguments(kind, item, args)},
        "model": model_id,
        "revision": revision,
        "scheduler": type(pipe.scheduler).__name__,
        "versions": {
            "cdgs_gen": cdgs_gen.__version__,
            "torch": torch.__version__,
            "diffusers": diffusers.__version__,
            "transformers": transformers.__version__,
            "python": platform.python_version(),
        },
        "device": device,
        "parallel": {"mode": args.parallel, "processes": world_size()},
        "seconds": round(seconds, 4),
        "nfe": result.window_evaluations,
        "nfe_total": sum(result.window_evaluations.values()),
        "scores": None if result.scores is None else result.scores[0].tolist(),
    }
