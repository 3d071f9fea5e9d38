"""``cdgs-gen``: batch generation of panoramas and long videos from a prompt file.

    cdgs-gen panorama --prompts prompts/panorama.txt --model stabilityai/stable-diffusion-2-base --method cdgs \\
        --width 4608 --seeds 0-9 --out runs/pano
    cdgs-gen video --prompts prompts/video.jsonl --model zai-org/CogVideoX-2b --num-frames 349 --out runs/video
    accelerate launch -m cdgs_gen.cli panorama ...      # the same job split over every GPU / node
    cdgs-gen panorama --prompts prompts/panorama.txt --out runs/demo   # no --model: the bundled demo model, offline

Items are (prompt line, seed) pairs. Every item has a deterministic seed (the line's ``seed``, or each of
``--seeds``) and a stable id ``p<line>-s<seed>`` that names its file; nothing is derived from the prompt text. A
file is written to a temporary name and renamed; its line is appended to ``manifest.jsonl`` only after the rename,
under a file lock, so killing the process at any moment (kill -9 included) loses at most the item in flight, never
leaves a half-written output under its final name, and never a manifest line without its file. Rerunning the same
command skips the items already in the manifest whose file exists. Under ``accelerate launch`` the items are dealt
to processes by index (no duplicates, the same seeds however the work is split) and all append to one manifest.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import platform
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from cdgs_gen.resampling import SCHEDULER_CHOICES

PANORAMA_METHODS = ("cdgs", "multidiffusion", "spotdiffusion", "sequential", "resample", "syncdiffusion")
VIDEO_METHODS = ("cdgs", "multidiffusion", "spotdiffusion", "sequential", "resample")
# per-line overrides a .jsonl prompt file may carry, and their types
OVERRIDES = {
    "panorama": {
        "negative_prompt": str,
        "seed": int,
        "width": int,
        "height": int,
        "method": str,
        "num_candidates": int,
        "num_inference_steps": int,
        "guidance_scale": float,
        "stride": int,
    },
    "video": {
        "negative_prompt": str,
        "seed": int,
        "num_frames": int,
        "method": str,
        "num_candidates": int,
        "num_inference_steps": int,
        "guidance_scale": float,
        "stride": int,
    },
}
MANIFEST = "manifest.jsonl"


def _default_candidates(method: str) -> int:
    """The population of the default search for cdgs (``CDGSConfig.panorama()``), one candidate for the baselines."""
    from cdgs_gen.search import CDGSConfig

    return CDGSConfig.panorama().num_candidates if method == "cdgs" else 1


class CLIError(Exception):
    """A problem with the command's input, reported in one line with exit code 2 before any work starts."""


@dataclass
class PromptLine:
    line: int  # 1-based line number in the prompt file: the item id's prompt part
    prompt: str
    overrides: dict = field(default_factory=dict)


@dataclass
class Item:
    id: str
    prompt: str
    seed: int
    args: dict


def parse_prompt_file(path: Path, kind: str) -> list[PromptLine]:
    """Reads a ``.txt`` (one prompt a line; blank lines and ``#`` comments skipped) or ``.jsonl`` prompt file.

    Raises:
        CLIError: naming the file and line of the first malformed line (nothing is evaluated as code).
    """
    path = Path(path)
    if not path.is_file():
        raise CLIError(f"prompt file {str(path)!r} does not exist.")
    suffix = path.suffix.lower()
    if suffix not in (".txt", ".jsonl"):
        raise CLIError(f"prompt file {str(path)!r} must be .txt or .jsonl, got {suffix or 'no suffix'}.")
    lines = []
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        if suffix == ".txt":
            lines.append(PromptLine(n, text))
            continue
        try:
            row = json.loads(text)
        except json.JSONDecodeError as error:
            raise CLIError(f"{path}:{n}: not valid JSON ({error.msg}).") from None
        if not isinstance(row, dict) or not isinstance(row.get("prompt"), str) or not row["prompt"].strip():
            raise CLIError(f"{path}:{n}: each line must be an object with a non-empty string 'prompt'.")
        overrides = {}
        for key, value in row.items():
            if key == "prompt":
                continue
            expected = OVERRIDES[kind].get(key)
            if expected is None:
                raise CLIError(f"{path}:{n}: unknown key {key!r}; allowed: prompt, {', '.join(OVERRIDES[kind])}.")
            ok = isinstance(value, expected) and not isinstance(value, bool)
            if expected is float:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok:
                raise CLIError(f"{path}:{n}: {key!r} must be {expected.__name__}, got {value!r}.")
            overrides[key] = value
        lines.append(PromptLine(n, row["prompt"].strip(), overrides))
    if not lines:
        raise CLIError(f"prompt file {str(path)!r} has no prompts.")
    return lines


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"3"`` or ``"1,4,7"`` (ranges inclusive, seeds >= 0) -> seeds."""
    seeds = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match or (match.group(2) is not None and int(match.group(2)) < int(match.group(1))):
            raise CLIError(f"--seeds must look like 0-9, 3 or 1,4,7 (seeds >= 0); got {text!r}.")
        lo = int(match.group(1))
        hi = int(match.group(2)) if match.group(2) is not None else lo
        seeds.extend(range(lo, hi + 1))
    if len(set(seeds)) != len(seeds):
        raise CLIError(f"--seeds repeats a seed: {text!r}.")
    return seeds


def build_items(lines: list[PromptLine], seeds: list[int], base_args: dict) -> list[Item]:
    """Every (line, seed) item in a fixed order; a line with its own ``seed`` yields that one item."""
    items = []
    for line in lines:
        own = line.overrides.get("seed")
        for seed in [own] if own is not None else seeds:
            args = {**base_args, **{k: v for k, v in line.overrides.items() if k != "seed"}}
            items.append(Item(f"p{line.line:04d}-s{seed}", line.prompt, seed, args))
    return items


def shard(items: list[Item], index: int, count: int) -> list[Item]:
    """The items process ``index`` of ``count`` owns: every count-th, so no item runs twice and none is lost."""
    return items[index::count]


# --- files and manifest ---------------------------------------------------------------------------------------


def finished_ids(out: Path) -> set[str]:
    """Ids whose manifest line exists and whose file is there (a line without its file does not count)."""
    path = out / MANIFEST
    done = set()
    if path.is_file():
        for raw in path.read_text().splitlines():
            try:
                row = json.loads(raw)
            except json.JSONDecodeError:  # a torn last line from a crash mid-append: that item is redone
                continue
            if (out / row.get("file", "")).is_file():
                done.add(row["id"])
    return done


@contextlib.contextmanager
def atomic_path(final: Path):
    """Yields a temporary path beside ``final`` (same suffix); renames it to ``final`` only if the block succeeds."""
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".partial{final.suffix}", dir=final.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def append_manifest(out: Path, row: dict) -> None:
    """Appends one line under an exclusive lock (processes share the file), flushed to disk."""
    with open(out / MANIFEST, "a+", encoding="utf-8") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            f.seek(0, os.SEEK_END)
            if f.tell() > 0:  # a crash mid-append leaves a torn last line: start a fresh one after it
                f.seek(f.tell() - 1)
                if f.read(1) != "\n":
                    f.write("\n")
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def clean_partials(out: Path) -> None:
    for partial in out.glob(".*.partial.*"):
        with contextlib.suppress(OSError):
            partial.unlink()


# --- model loading ------------------------------------------------------------------------------------------------


def load_pipeline(kind: str, model: str | None, dtype: str, revision: str | None):
    import torch

    torch_dtype = getattr(torch, dtype)
    if model is None:
        from cdgs_gen.synthetic import load_demo_panorama, load_demo_video

        print(f"cdgs-gen: no --model given: using the bundled demo {kind} model (synthetic world, offline).")
        return (load_demo_panorama() if kind == "panorama" else load_demo_video()), "cdgs-gen-demo", None
    try:
        if kind == "video":
            from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline as cls
        else:
            from diffusers import DiffusionPipeline

            config = DiffusionPipeline.load_config(model, revision=revision)
            if "XL" in config.get("_class_name", ""):
                from cdgs_gen.pipelines.pipeline_cdgs_panorama_xl import CDGSPanoramaXLPipeline as cls
            else:
                from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline as cls
        pipe = cls.from_pretrained(model, torch_dtype=torch_dtype, revision=revision)
    except Exception as error:
        offline = " (offline: HF_HUB_OFFLINE is set)" if os.environ.get("HF_HUB_OFFLINE") else ""
        first = str(error).splitlines()[0] if str(error) else ""
        raise CLIError(f"cannot load model {model!r}{offline}: {type(error).__name__}: {first}") from None
    return pipe, model, _resolved_revision(pipe, revision)


def choose_scheduler(pipe, kind: str, name: str | None) -> None:
    """``--scheduler NAME`` builds that scheduler from the loaded one's config; without it a scheduler the search
    cannot use (the PNDM of SD 1.x / 2.x checkpoints) is converted, as the pipelines themselves do."""
    from cdgs_gen.pipelines.common import ensure_supported_scheduler, scheduler_from_config

    if name is not None:
        pipe.scheduler = scheduler_from_config(name, pipe.scheduler.config)
    else:
        ensure_supported_scheduler(pipe, "ddim" if kind == "panorama" else "cogvideox-ddim")


def _resolved_revision(pipe, revision):
    path = str(getattr(pipe.config, "_name_or_path", "") or "")
    parts = Path(path).parts
    if "snapshots" in parts:  # a hub cache path: .../snapshots/<commit>
        return parts[parts.index("snapshots") + 1]
    return revision


# --- generation ---------------------------------------------------------------------------------------------------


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
    if a.get("stride") is not None:
        kw["stride"] = a["stride"]
    if kind == "panorama":
        kw.update(height=a["height"], width=a["width"], circular_padding=args.circular)
    else:
        kw.update(num_frames=a["num_frames"])
    return kw


def validate(pipe, kind: str, items: list[Item], args) -> None:
    """Runs each distinct argument set through the pipeline's own checks before any generation."""
    seen = set()
    for item in items:
        kw = _call_kwargs(kind, item, args)
        key = json.dumps(kw, sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        try:
            pipe.validate_call(prompt=item.prompt, **kw)
        except ValueError as error:
            raise CLIError(f"item {item.id}: {error}") from None


def generate_item(pipe, kind: str, item: Item, args, device: str, out: Path, model_id: str, revision) -> dict:
    import torch

    kw = _call_kwargs(kind, item, args)
    b = kw["num_candidates"]
    # one generator per candidate, seeded from the item seed: the same output whatever process runs it
    generators = [torch.Generator("cpu").manual_seed(item.seed * 1000 + k) for k in range(b)]
    start = time.perf_counter()
    if kind == "panorama":
        result = pipe(item.prompt, generator=generators, **kw)
        final = out / f"{item.id}.png"
        with atomic_path(final) as tmp:
            result.images[0].save(tmp, format="PNG")
    else:
        from diffusers.utils import export_to_video

        result = pipe(item.prompt, generator=generators, **kw)
        final = out / f"{item.id}.mp4"
        with atomic_path(final) as tmp:
            export_to_video(result.frames[0], str(tmp), fps=args.fps)
    seconds = time.perf_counter() - start
    import diffusers
    import transformers

    import cdgs_gen

    return {
        "id": item.id,
        "file": final.name,
        "kind": kind,
        "prompt": item.prompt,
        "seed": item.seed,
        "method": kw["method"],
        "arguments": {**item.args, **{k: v for k, v in kw.items()}},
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
        "seconds": round(seconds, 4),
        "nfe": result.window_evaluations,
        "nfe_total": sum(result.window_evaluations.values()),
        "scores": None if result.scores is None else result.scores[0].tolist(),
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cdgs-gen", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="kind", required=True)
    for kind in ("panorama", "video"):
        p = sub.add_parser(kind, help=f"generate {kind}s from a prompt file")
        p.add_argument("--prompts", type=Path, required=True, help=".txt (one prompt a line) or .jsonl")
        p.add_argument("--model", default=None, help="hub id or local folder (default: the bundled demo model)")
        p.add_argument("--revision", default=None)
        p.add_argument(
            "--method", default="cdgs", help=f"one of {PANORAMA_METHODS if kind == 'panorama' else VIDEO_METHODS}"
        )
        p.add_argument("--seeds", default="0", help="e.g. 0-9, 3 or 1,4,7 (default 0)")
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--num-candidates", type=int, default=None, help="population B (default 4 for cdgs, else 1)")
        p.add_argument(
            "--scheduler",
            default=None,
            choices=list(SCHEDULER_CHOICES),
            help="build this scheduler from the checkpoint's scheduler config (default: the checkpoint's own when the "
            "search supports it, else DDIM for SD / CogVideoX-DDIM for CogVideoX, with one logged line)",
        )
        p.add_argument("--steps", type=int, default=None, help="denoising steps (default 50 panorama, 30 video)")
        p.add_argument("--guidance-scale", type=float, default=None)
        p.add_argument("--negative-prompt", default=None)
        p.add_argument("--stride", type=int, default=None)
        if kind == "panorama":
            p.add_argument("--width", type=int, default=None, help="px (default 4608, demo 512)")
            p.add_argument("--height", type=int, default=None, help="px (default 512, demo 64)")
            p.add_argument("--circular", action="store_true", help="360-degree panorama")
        else:
            p.add_argument("--num-frames", type=int, default=None, help="4k+1 (default 349, demo 49)")
            p.add_argument("--fps", type=int, default=8)
        p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: accelerate's device)")
        p.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
        p.add_argument("--cpu-offload", action="store_true", help="enable_model_cpu_offload()")
        p.add_argument("--vae-tiling", action="store_true", help="vae.enable_tiling()")
        p.add_argument("--max-batch-windows", type=int, default=None)
        p.add_argument("--compile", action="store_true", help="torch.compile the denoiser")
    return parser


def _defaults(kind: str, args, demo: bool) -> dict:
    method = args.method
    allowed = PANORAMA_METHODS if kind == "panorama" else VIDEO_METHODS
    if method not in allowed:
        raise CLIError(f"--method must be one of {allowed}, got {method!r}.")
    base = {
        "method": method,
        "num_candidates": args.num_candidates if args.num_candidates is not None else _default_candidates(method),
        "num_inference_steps": args.steps if args.steps is not None else (50 if kind == "panorama" else 30),
        "guidance_scale": args.guidance_scale
        if args.guidance_scale is not None
        else (1.0 if demo else 7.5 if kind == "panorama" else 6.0),
        "negative_prompt": args.negative_prompt,
        "stride": args.stride,
    }
    if kind == "panorama":
        base["height"] = args.height or (64 if demo else 512)
        base["width"] = args.width or (512 if demo else 4608)
    else:
        base["num_frames"] = args.num_frames or (49 if demo else 349)
    for name in ("num_candidates", "num_inference_steps"):
        if base[name] < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be >= 1, got {base[name]}.")
    return base


def _check_out(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as error:
        raise CLIError(f"output folder {str(out)!r} is not writable: {error.strerror or error}.") from None


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    kind = args.kind
    from accelerate import PartialState

    state = PartialState(cpu=args.device == "cpu")
    demo = args.model is None
    lines = parse_prompt_file(args.prompts, kind)
    seeds = parse_seeds(args.seeds)
    base = _defaults(kind, args, demo)
    items = build_items(lines, seeds, base)
    for item in items:
        method = item.args["method"]
        allowed = PANORAMA_METHODS if kind == "panorama" else VIDEO_METHODS
        if method not in allowed:
            raise CLIError(f"item {item.id}: method must be one of {allowed}, got {method!r}.")
    _check_out(args.out)
    pipe, model_id, revision = load_pipeline(kind, args.model, args.dtype, args.revision)
    choose_scheduler(pipe, kind, args.scheduler)
    validate(pipe, kind, items, args)

    device = args.device or str(state.device)
    if args.cpu_offload:
        pipe.enable_model_cpu_offload(device=device)
    else:
        pipe.to(device)
    if args.vae_tiling:
        pipe.vae.enable_tiling()
    if args.compile:
        import torch

        name = "unet" if kind == "panorama" else "transformer"
        setattr(pipe, name, torch.compile(getattr(pipe, name)))

    if state.is_main_process:
        clean_partials(args.out)
    state.wait_for_everyone()
    done = finished_ids(args.out)
    mine = [i for i in shard(items, state.process_index, state.num_processes) if i.id not in done]
    from tqdm.auto import tqdm

    skipped = len(shard(items, state.process_index, state.num_processes)) - len(mine)
    if skipped and state.is_main_process:
        print(f"cdgs-gen: resuming: {len(done)} of {len(items)} items already done.")
    for item in tqdm(
        mine,
        desc=f"cdgs-gen {kind} [{state.process_index}]",
        unit="item",
        disable=not state.is_local_main_process and state.num_processes > 1,
    ):
        row = generate_item(pipe, kind, item, args, device, args.out, model_id, revision)
        append_manifest(args.out, row)
    state.wait_for_everyone()
    if state.is_main_process:
        print(f"cdgs-gen: {len(finished_ids(args.out))} of {len(items)} items in {args.out / MANIFEST}")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        return run(argv)
    except CLIError as error:
        print(f"cdgs-gen: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
