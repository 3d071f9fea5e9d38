"""``cdgs-gen``: batch generation of panoramas and long videos from a prompt file.

    cdgs-gen panorama --prompts prompts/panorama.txt --model stabilityai/stable-diffusion-2-base --method cdgs \\
        --width 4608 --seeds 0-9 --out runs/pano
    cdgs-gen video --prompts prompts/video.jsonl --model zai-org/CogVideoX-2b --num-frames 349 --out runs/video
    accelerate launch -m cdgs_gen.cli panorama ...      # the same job split over every GPU / node
    cdgs-gen panorama --prompts prompts/panorama.txt --out runs/demo   # no --model: the bundled demo model, offline
    cdgs-gen app                                                       # the web page (pip install "cdgs-gen[app]")

Items are (prompt line, seed) pairs. Every item has a deterministic seed (the line's ``seed``, or each of
``--seeds``) and a stable id ``p<line>-s<seed>`` that names its file; nothing is derived from the prompt text. A
file is written to a temporary name and renamed; its line is appended to ``manifest.jsonl`` only after the rename,
under a file lock, so killing the process at any moment (kill -9 included) loses at most the item in flight, never
leaves a half-written output under its final name, and never a manifest line without its file. Rerunning the same
command skips the items already in the manifest whose file exists. Each manifest line carries a ``key``: a hash of
everything that makes the item (prompt, seed, every generation argument, model, revision, scheduler); a rerun into
the same folder with other arguments is refused before any work, naming the first differing item (one folder holds
one setting, so its manifest never lies). Under ``accelerate launch`` the items are dealt to processes by index (no
duplicates, the same seeds however the work is split) and all append to one manifest. Any number of independent
processes may share one ``--out``: each item is claimed (an exclusive ``.claims/<id>.claim``) before it is computed,
so it is computed once; a claim left by a killed process is taken over. Every bad input is one line on stderr and
exit code 2 before the model loads or the output folder is made.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import math
import os
import platform
import re
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from cdgs_gen.manifest import MANIFEST, ManifestError, read_manifest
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
# jsonl keys that name files (read relative to the prompt file), per kind; checked and read before any work
ANCHOR_KEYS = {"panorama": ("image", "image_position"), "video": ("video", "image", "keyframes")}
IMAGE_FILE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
VIDEO_FILE_EXTS = (".mp4", ".gif", ".webm", ".mov", ".avi")
# Seeds are 32-bit (what every RNG takes); a --seeds list is at most this long (it is built in memory).
MAX_SEED = 2**32 - 1
MAX_SEEDS = 100_000
CLAIMS = ".claims"
# Generation arguments that must be positive ints, and the float ones (finite, >= 0).
POSITIVE_INTS = ("width", "height", "num_frames", "num_inference_steps", "num_candidates", "stride")
NONNEGATIVE_FLOATS = ("guidance_scale",)


def _crash_point(name: str) -> None:
    """Test hook: ``CDGS_GEN_KILL_AT=<name>`` makes the process SIGKILL itself here (the kill -9 tests); with
    ``CDGS_GEN_KILL_RANK=<r>`` only process ``r`` of a group does."""
    if os.environ.get("CDGS_GEN_KILL_AT") != name:
        return
    rank = os.environ.get("CDGS_GEN_KILL_RANK")
    if rank is None or int(rank) == _rank():
        os.kill(os.getpid(), signal.SIGKILL)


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


def _anchor_path(value, where: str, key: str, root: Path, allow_absolute: bool, exts: tuple[str, ...]) -> str:
    """A file a jsonl line names: relative to the prompt file's folder and inside it (absolute only with
    ``--allow-absolute-paths``), an existing file of an allowed type. Returns the resolved path."""
    if not isinstance(value, str) or not value.strip():
        raise CLIError(f"{where}: {key!r} must be a file path (a string), got {value!r}.")
    given = Path(value)
    if given.is_absolute() and not allow_absolute:
        raise CLIError(f"{where}: {key!r} is the absolute path {value!r}; pass --allow-absolute-paths to allow it.")
    path = (given if given.is_absolute() else root / given).resolve()
    if not given.is_absolute() and root.resolve() not in path.parents:
        raise CLIError(f"{where}: {key!r} path {value!r} leaves the prompt file's folder {str(root)!r}.")
    if path.suffix.lower() not in exts:
        raise CLIError(f"{where}: {key!r} file {value!r} must be one of {', '.join(exts)}.")
    if not path.is_file():
        raise CLIError(f"{where}: {key!r} file {value!r} {_not_a_file(path)} ({path}).")
    return str(path)


def _not_a_file(path: Path) -> str:
    """Why an existing-looking path is not a regular file, in the words of what it is."""
    import stat

    if path.is_symlink() and not path.exists():
        return f"is a broken symbolic link (to {os.readlink(path)!r})"
    if not path.exists():
        return "does not exist"
    mode = path.stat().st_mode
    for test, what in (
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a named pipe"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISDIR, "a directory"),
    ):
        if test(mode):
            link = f" (through the symbolic link to {os.readlink(path)!r})" if path.is_symlink() else ""
            return f"is {what}{link}, not a regular file"
    return "is not a regular file"


def read_image_file(path: str, where: str = "image"):
    """A PIL image, fully read (a corrupt or truncated file is a CLIError naming it)."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            return image.convert("RGB")
    except (OSError, SyntaxError, ValueError) as error:
        raise CLIError(f"{where}: {path} is not a readable image ({type(error).__name__}: {error}).") from None


def read_video_file(path: str, where: str = "video"):
    """`(F, H, W, 3)` uint8 frames (imageio; a file it cannot read is a CLIError naming it)."""
    import imageio.v3 as iio
    import numpy as np

    try:
        frames = iio.imread(path)
    except Exception as error:  # imageio's plugins raise assorted types for unreadable files
        raise CLIError(f"{where}: {path} is not a readable video ({type(error).__name__}: {error}).") from None
    return np.ascontiguousarray(frames[None] if frames.ndim == 3 else frames)[..., :3]


def _digest(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _parse_anchors(kind: str, key: str, value, where: str, root: Path, allow_absolute: bool) -> dict:
    """The overrides a jsonl anchor key gives: resolved paths, each file read once here (so a missing or unreadable
    one stops the command before any work) and its content digest (so a changed file is a different item)."""
    if key == "image_position":
        ok = isinstance(value, (int, str)) and not isinstance(value, bool)
        if isinstance(value, list):
            ok = all(isinstance(v, (int, str)) and not isinstance(v, bool) for v in value) and bool(value)
        if not ok:
            raise CLIError(f"{where}: 'image_position' must be an int (px), a name or a list of them, got {value!r}.")
        return {key: value}
    if key == "keyframes":
        if not isinstance(value, dict) or not value:
            raise CLIError(f"{where}: 'keyframes' must be an object of frame index -> image path, got {value!r}.")
        resolved = {}
        for frame, file in value.items():
            if not (isinstance(frame, str) and frame.isdigit()):
                raise CLIError(f"{where}: 'keyframes' key {frame!r} must be a frame index (digits).")
            index = str(int(frame))
            resolved[index] = _anchor_path(file, where, f"keyframes[{frame}]", root, allow_absolute, IMAGE_FILE_EXTS)
            read_image_file(resolved[index], where)
        return {key: resolved, f"{key}_sha256": {k: _digest(v) for k, v in resolved.items()}}
    if key == "video":
        path = _anchor_path(value, where, key, root, allow_absolute, VIDEO_FILE_EXTS)
        read_video_file(path, where)
        return {key: path, f"{key}_sha256": _digest(path)}
    # image: one path (video: the first frame), or a list of paths for a panorama's several images
    values = value if isinstance(value, list) and kind == "panorama" else [value]
    if not values:
        raise CLIError(f"{where}: 'image' is an empty list.")
    paths = [_anchor_path(v, where, key, root, allow_absolute, IMAGE_FILE_EXTS) for v in values]
    for path in paths:
        read_image_file(path, where)
    single = not isinstance(value, list)
    return {key: paths[0] if single else paths, f"{key}_sha256": [_digest(p) for p in paths]}


def parse_prompt_file(path: Path, kind: str, allow_absolute_paths: bool = False) -> list[PromptLine]:
    """Reads a ``.txt`` (one prompt a line; blank lines and ``#`` comments skipped) or ``.jsonl`` prompt file.

    A jsonl line may also name anchor files (panorama: ``image``, ``image_position``; video: ``video``, ``image``,
    ``keyframes``), relative to the prompt file's folder and inside it, absolute only with ``allow_absolute_paths``;
    each is read here, so a missing or unreadable file is a ``file:line`` error before any work.

    Raises:
        CLIError: naming the file and line of the first malformed line (nothing is evaluated as code).
    """
    path = Path(path)
    if path.is_dir():
        raise CLIError(f"prompt file {str(path)!r} is a directory, not a file.")
    if not path.is_file():
        raise CLIError(f"prompt file {str(path)!r} {_not_a_file(path)}.")
    suffix = path.suffix.lower()
    if suffix not in (".txt", ".jsonl"):
        raise CLIError(f"prompt file {str(path)!r} must be .txt or .jsonl, got {suffix or 'no suffix'}.")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CLIError(f"prompt file {str(path)!r} cannot be read: {error.strerror or error}.") from None
    if b"\x00" in data:
        raise CLIError(f"prompt file {str(path)!r} is binary (a NUL byte at offset {data.index(0)}), not text.")
    try:
        text_all = data.decode("utf-8-sig")  # a UTF-8 byte-order mark is not part of the first line
    except UnicodeDecodeError as error:
        raise CLIError(
            f"prompt file {str(path)!r} is not UTF-8 (byte {error.start}: {data[error.start : error.start + 1]!r})."
        ) from None
    lines = []
    for n, raw in enumerate(text_all.splitlines(), 1):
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
        except RecursionError:
            raise CLIError(f"{path}:{n}: JSON nested too deeply.") from None
        if not isinstance(row, dict) or not isinstance(row.get("prompt"), str) or not row["prompt"].strip():
            raise CLIError(f"{path}:{n}: each line must be an object with a non-empty string 'prompt'.")
        overrides = {}
        for key, value in row.items():
            if key == "prompt":
                continue
            if key in ANCHOR_KEYS[kind]:
                overrides.update(_parse_anchors(kind, key, value, f"{path}:{n}", path.parent, allow_absolute_paths))
                continue
            expected = OVERRIDES[kind].get(key)
            if expected is None:
                allowed = ", ".join([*OVERRIDES[kind], *ANCHOR_KEYS[kind]])
                raise CLIError(f"{path}:{n}: unknown key {key!r}; allowed: prompt, {allowed}.")
            ok = isinstance(value, expected) and not isinstance(value, bool)
            if expected is float:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok:
                raise CLIError(f"{path}:{n}: {key!r} must be {expected.__name__}, got {value!r}.")
            if expected is float and not math.isfinite(value):
                raise CLIError(f"{path}:{n}: {key!r} must be a finite number, got {value!r}.")
            if key == "seed" and not 0 <= value <= MAX_SEED:
                raise CLIError(f"{path}:{n}: 'seed' must be in [0, {MAX_SEED}], got {value!r}.")
            overrides[key] = value
        lines.append(PromptLine(n, row["prompt"].strip(), overrides))
    if not lines:
        raise CLIError(f"prompt file {str(path)!r} has no prompts.")
    return lines


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"3"`` or ``"1,4,7"`` (ranges inclusive, seeds >= 0) -> seeds."""
    ranges, count = [], 0
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d{1,20})\s*(?:-\s*(\d{1,20})\s*)?", part)
        if not match or (match.group(2) is not None and int(match.group(2)) < int(match.group(1))):
            raise CLIError(f"--seeds must look like 0-9, 3 or 1,4,7 (seeds >= 0); got {text!r}.")
        lo = int(match.group(1))
        hi = int(match.group(2)) if match.group(2) is not None else lo
        if hi > MAX_SEED:
            raise CLIError(f"--seeds must be in [0, {MAX_SEED}]; got {text!r}.")
        count += hi - lo + 1
        if count > MAX_SEEDS:
            raise CLIError(f"--seeds lists more than {MAX_SEEDS} seeds; got {text!r}.")
        ranges.append((lo, hi))
    seeds = [seed for lo, hi in ranges for seed in range(lo, hi + 1)]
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


def finished_rows(out: Path) -> dict[str, dict]:
    """Manifest rows by id whose file is there (a line without its file does not count; a torn line is skipped and
    its item redone)."""
    try:
        rows = read_manifest(out)
    except ManifestError as error:
        raise CLIError(str(error)) from None
    return {row["id"]: row for row in rows if "id" in row and (out / row["file"]).is_file()}


def finished_ids(out: Path) -> set[str]:
    return set(finished_rows(out))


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


def claim(out: Path, item_id: str) -> bool:
    """Claims ``item_id`` for this process (an exclusive claim file); False when a live process holds it. A claim
    left by a process that is gone (same host, no such pid) is taken over."""
    folder = out / CLAIMS
    folder.mkdir(exist_ok=True)
    path = folder / f"{item_id}.claim"
    me = json.dumps({"pid": os.getpid(), "host": socket.gethostname()})
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileNotFoundError:  # another process removed the (empty) claims folder as it finished
            folder.mkdir(exist_ok=True)
            continue
        except FileExistsError:
            if _claim_is_stale(path):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                continue
            return False
        except OSError as error:
            raise CLIError(f"cannot claim {item_id} in {out}: {error.strerror or error}.") from None
        try:
            _write_claim(fd, me)
        except OSError as error:  # e.g. the disk filled up between the claim's creation and its write
            with contextlib.suppress(OSError):
                path.unlink()
            raise CLIError(f"cannot claim {item_id} in {out}: {error.strerror or error}.") from None
        return True
    return False


def _write_claim(fd: int, text: str) -> None:
    with os.fdopen(fd, "w") as f:
        f.write(text)


def remove_empty_claims(out: Path) -> None:
    """The claims folder goes once no claim is left in it (another process may still be adding one: then it stays)."""
    with contextlib.suppress(OSError):
        (out / CLAIMS).rmdir()


def _claim_is_stale(path: Path) -> bool:
    """Whether a claim's process is gone (this host, no such pid), or the claim was torn by a kill -9 between its
    creation and its write (then nobody can be working on it)."""
    try:
        owner = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        owner = {}
    return owner.get("host", socket.gethostname()) == socket.gethostname() and not _alive(owner.get("pid"))


def _alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_claims(out: Path) -> None:
    """Removes claims whose process is gone (a kill -9 between claiming and releasing)."""
    for path in (out / CLAIMS).glob("*.claim") if (out / CLAIMS).is_dir() else []:
        if _claim_is_stale(path):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()


def release(out: Path, item_id: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        (out / CLAIMS / f"{item_id}.claim").unlink()


@contextlib.contextmanager
def atomic_path(final: Path):
    """Yields a temporary path beside ``final`` (same suffix); renames it to ``final`` only if the block succeeds."""
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.{_owner()}.", suffix=f".partial{final.suffix}", dir=final.parent)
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
            f.write(json.dumps(row, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _owner() -> str:
    """This process in a temporary file's name (host hash and pid), so a cleaner can tell a live writer's file from a
    killed one's."""
    host = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
    return f"o{host}-{os.getpid()}"


_OWNER = re.compile(r"\.o([0-9a-f]{8})-(\d+)\.")


def clean_partials(out: Path) -> None:
    """Removes what a killed process leaves: partial outputs and writability probes (both named ``.*.partial.*``).
    A file whose writer is alive (another process on the same folder) is left alone."""
    here = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
    for partial in out.glob(".*.partial.*"):
        owner = _OWNER.search(partial.name)
        if owner and (owner.group(1) != here or _alive(int(owner.group(2)))):
            continue
        with contextlib.suppress(OSError):
            partial.unlink()


# --- model loading ------------------------------------------------------------------------------------------------


def load_pipeline(kind: str, model: str | None, dtype: str, revision: str | None):
    """The pipeline, loaded quietly (no per-component progress bar, no type warnings for the demo's stand-ins):
    what the command writes to stderr is its own one-line errors."""
    from diffusers.utils import logging as diffusers_logging

    before = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()
    diffusers_logging.disable_progress_bar()
    try:
        return _load_pipeline(kind, model, dtype, revision)
    finally:
        diffusers_logging.set_verbosity(before)
        diffusers_logging.enable_progress_bar()


def _load_pipeline(kind: str, model: str | None, dtype: str, revision: str | None):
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


def key_arguments(kind: str, item: Item, args: argparse.Namespace) -> dict:
    """What an item's key hashes beyond prompt, seed and model: the pipeline arguments, the anchor files (paths and
    content digests) and, for video, whether it was streamed (a different way to make it)."""
    kw = _call_kwargs(kind, item, args)
    anchors = {k: v for k, v in item.args.items() if k.split("_sha256")[0] in ANCHOR_KEYS[kind]}
    stream = {"stream": True} if kind == "video" and getattr(args, "stream", False) else {}
    return {**kw, **anchors, **stream}


def _validation_sink(frames) -> None:
    """Stands for the streaming writer in the pipeline's checks (a streamed call must have a callable sink)."""


def anchor_kwargs(kind: str, item: Item) -> dict:
    """The item's anchor files, read, as the pipeline takes them (``image`` / ``image_position``; ``video`` /
    ``image`` / ``keyframes``)."""
    a, kw = item.args, {}
    if a.get("image") is not None:
        images = a["image"] if isinstance(a["image"], list) else [a["image"]]
        read = [read_image_file(path, f"item {item.id}") for path in images]
        kw["image"] = read if isinstance(a["image"], list) else read[0]
    if kind == "panorama" and a.get("image_position") is not None:
        kw["image_position"] = a["image_position"]
    if kind == "video" and a.get("video") is not None:
        kw["video"] = read_video_file(a["video"], f"item {item.id}")
    if kind == "video" and a.get("keyframes"):
        kw["keyframes"] = {int(k): read_image_file(v, f"item {item.id}") for k, v in a["keyframes"].items()}
    return kw


# Bytes per latent value the search keeps per candidate (float32 noise, clean, current and model output latents, the
# callback's canvas, a refill draw) and per decoded value (the float32 image, its uint8 copy, the saved file's buffer).
SEARCH_COPIES, DECODE_BYTES = 6 * 4, 4 + 1 + 1


def memory_needed(pipe, kind: str, kw: dict) -> dict[str, int]:
    """Bytes one item needs, estimated before any work: the search's latents (every candidate) and the decoded output
    (one at a time). A model's own activations are not counted: they depend on the window, not on the length."""
    if kind == "panorama":
        factor, channels = pipe.vae_scale_factor, pipe.unet.config.in_channels
        latent = channels * (kw["height"] // factor) * (kw["width"] // factor)
        decoded = 3 * kw["height"] * kw["width"]
    else:
        spatial, temporal = pipe.vae_scale_factor_spatial, pipe.vae_scale_factor_temporal
        channels = pipe.transformer.config.in_channels
        height = kw.get("height") or pipe.transformer.config.sample_height * spatial
        width = kw.get("width") or pipe.transformer.config.sample_width * spatial
        frames = (kw["num_frames"] - 1) // temporal + 1
        latent = channels * frames * (height // spatial) * (width // spatial)
        decoded = 3 * kw["num_frames"] * height * width
    return {"latents": latent * kw["num_candidates"] * SEARCH_COPIES, "decoded": decoded * DECODE_BYTES}


def available_memory(device: str | None) -> tuple[int | None, str]:
    """Free bytes where the latents live (a CUDA device's free memory, else this machine's available memory)."""
    import torch

    if device is not None and device.startswith("cuda") and torch.cuda.is_available():
        return int(torch.cuda.mem_get_info(torch.device(device))[0]), f"free on {device}"
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "available on this machine"
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "available on this machine"
    except (ValueError, OSError, AttributeError):
        return None, ""


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_memory(pipe, kind: str, item: Item, kw: dict, device: str | None, streamed: bool = False) -> None:
    """Refuses, in one line with the figures, an item whose latents or decoded output cannot fit (a streamed video is
    decoded chunk by chunk: only its latents count)."""
    need = memory_needed(pipe, kind, kw)
    if streamed:
        need["decoded"] = 0
    free, where = available_memory(device)
    host, host_where = available_memory("cpu")
    size = f"{kw['width']} x {kw['height']} px" if kind == "panorama" else f"{kw['num_frames']} frames"
    for part, limit, place in (("latents", free, where), ("decoded", host, host_where)):
        if limit is not None and need[part] > limit:
            what = (
                f"its search latents need about {_gib(need[part])} ({kw['num_candidates']} candidates)"
                if part == "latents"
                else f"its decoded output needs about {_gib(need[part])}"
            )
            raise CLIError(
                f"item {item.id}: a {size} {kind} does not fit: {what}, {_gib(limit)} {place}. Make it smaller "
                f"(--width / --height / --num-frames) or use fewer --num-candidates."
            )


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
        check_memory(pipe, kind, item, kw, args.device, streamed=bool(streamed))
        try:
            pipe.validate_call(
                prompt=item.prompt, **kw, **anchor_kwargs(kind, item), **streamed, parallel=_search_parallel(args)
            )
        except ValueError as error:
            raise CLIError(f"item {item.id}: {error}") from None


def _search_parallel(args) -> str | None:
    """The pipelines' ``parallel`` for ``--parallel``: None when whole items are dealt to processes."""
    return None if args.parallel == "items" or _world_size() == 1 else args.parallel


def candidate_seed(seed: int, k: int) -> int:
    """Candidate ``k``'s seed of an item: a 64-bit hash of (seed, k), so no two (seed, k) pairs share a stream
    (``seed * 1000 + k`` collided once a population exceeded 1000)."""
    digest = hashlib.sha256(f"cdgs-gen/{seed}/{k}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def generate_item(pipe, kind: str, item: Item, args, device: str, out: Path, model_id: str, revision) -> dict | None:
    """Generates one item and writes its file; returns its manifest row. Under ``--parallel candidates|windows``
    every process of the group makes the call and process 0 alone writes (the others return None)."""
    import torch

    kw = _call_kwargs(kind, item, args)
    parallel = _search_parallel(args)
    writes = parallel is None or _rank() == 0
    b = kw["num_candidates"]
    # one generator per candidate, seeded from the item seed: the same output whatever process runs it
    generators = [torch.Generator("cpu").manual_seed(candidate_seed(item.seed, k)) for k in range(b)]
    start = time.perf_counter()
    anchors = anchor_kwargs(kind, item)
    if not writes:  # a helper process of one parallel generation: its share of the search, no file
        sink = {"frame_sink": _validation_sink} if kind == "video" and args.stream else {}
        pipe(item.prompt, generator=generators, **kw, **anchors, **sink, parallel=parallel, output_type="latent")
        return None
    if kind == "panorama":
        result = pipe(item.prompt, generator=generators, **kw, **anchors, parallel=parallel)
        final = out / f"{item.id}.png"
        with atomic_path(final) as tmp:
            result.images[0].save(tmp, format="PNG")
            _crash_point("partial-written")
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

                result = pipe(item.prompt, generator=generators, frame_sink=sink, **kw, **anchors, parallel=parallel)
            finally:
                writer.close()
    else:
        from diffusers.utils import export_to_video

        result = pipe(item.prompt, generator=generators, **kw, **anchors, parallel=parallel)
        final = out / f"{item.id}.mp4"
        with atomic_path(final) as tmp:
            export_to_video(result.frames[0], str(tmp), fps=args.fps)
    seconds = time.perf_counter() - start
    import diffusers
    import transformers

    import cdgs_gen

    _crash_point("renamed")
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
        "parallel": {"mode": args.parallel, "processes": _world_size()},
        "seconds": round(seconds, 4),
        "nfe": result.window_evaluations,
        "nfe_total": sum(result.window_evaluations.values()),
        "scores": None if result.scores is None else result.scores[0].tolist(),
    }


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (``cdgs-gen: error: ...``, exit 2), like every other refused input."""

    def error(self, message):
        self.exit(2, f"cdgs-gen: error: {self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(prog="cdgs-gen", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
            p.add_argument(
                "--stream",
                action="store_true",
                help="generate each video in chunks and write its frames as they are final (flat memory at any "
                "length; one video per item)",
            )
        p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: accelerate's device)")
        p.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
        p.add_argument("--cpu-offload", action="store_true", help="enable_model_cpu_offload()")
        p.add_argument("--vae-tiling", action="store_true", help="vae.enable_tiling()")
        p.add_argument("--max-batch-windows", type=int, default=None)
        p.add_argument("--compile", action="store_true", help="torch.compile the denoiser")
        p.add_argument(
            "--parallel",
            default="items",
            choices=["items", "candidates", "windows"],
            help="under accelerate launch: deal whole items to processes (default), or run each item on all of them "
            "(its candidates, or its windows, split between the processes; process 0 writes)",
        )
        p.add_argument(
            "--allow-absolute-paths",
            action="store_true",
            help="let jsonl anchor files (image, video, keyframes) be absolute paths outside the prompt file's folder",
        )
    return parser


def _defaults(kind: str, args, demo: bool) -> dict:
    """The generation arguments of the flags (None: the default; 0 is a value, and refused like any bad one)."""
    method = args.method
    allowed = PANORAMA_METHODS if kind == "panorama" else VIDEO_METHODS
    if method not in allowed:
        raise CLIError(f"--method must be one of {allowed}, got {method!r}.")

    def given(value, default):
        return default if value is None else value

    base = {
        "method": method,
        "num_candidates": given(args.num_candidates, _default_candidates(method)),
        "num_inference_steps": given(args.steps, 50 if kind == "panorama" else 30),
        "guidance_scale": given(args.guidance_scale, 1.0 if demo else 7.5 if kind == "panorama" else 6.0),
        "negative_prompt": args.negative_prompt,
        "stride": args.stride,
    }
    if kind == "panorama":
        base["height"] = given(args.height, 64 if demo else 512)
        base["width"] = given(args.width, 512 if demo else 4608)
    else:
        base["num_frames"] = given(args.num_frames, 49 if demo else 349)
    flags = {"num_inference_steps": "--steps"}
    check_generation_args(base, lambda name: flags.get(name, "--" + name.replace("_", "-")))
    for name in ("max_batch_windows", "fps"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be >= 1, got {value}.")
    return base


def check_generation_args(values: dict, label) -> None:
    """Positive ints and finite non-negative floats, each error naming ``label(name)`` (a flag or an item's key)."""
    for name in POSITIVE_INTS:
        value = values.get(name)
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
            raise CLIError(f"{label(name)} must be an int >= 1, got {value!r}.")
    for name in NONNEGATIVE_FLOATS:
        value = values.get(name)
        if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise CLIError(f"{label(name)} must be a finite number >= 0, got {value!r}.")


def check_device(device: str | None) -> None:
    """A device the machine has, checked before the model loads."""
    if device is None:
        return
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise CLIError(f"--device must be a torch device such as cpu, cuda or cuda:1, got {device!r}.") from None
    if parsed.type == "cpu":
        return
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (parsed.index is not None and parsed.index >= count):
            raise CLIError(f"--device {device!r} is not available here ({count} CUDA device(s)).")
        return
    backend = getattr(torch, parsed.type, None) or getattr(torch.backends, parsed.type, None)
    if backend is None or not getattr(backend, "is_available", lambda: False)():
        raise CLIError(f"--device {device!r} is not available here.")


def _check_out(out: Path) -> None:
    """The output folder can be made and written, checked without creating anything (nothing is left behind when a
    later check refuses the command)."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"output folder {str(out)!r} exists and is not a folder.")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CLIError(f"output folder {str(out)!r} is not writable: {str(probe)!r} is not a folder.")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise CLIError(f"output folder {str(out)!r} is not writable ({str(probe)!r} is read-only).")


def _make_out(out: Path) -> None:
    """Creates the output folder and proves it writable with a probe named like a partial (a kill -9 mid-probe
    leaves a file the next run cleans)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=f".write-test.{_owner()}.", suffix=".partial.probe"):
            _crash_point("probe")
    except OSError as error:
        raise CLIError(f"output folder {str(out)!r} is not writable: {error.strerror or error}.") from None


def _check_resume(kind, items, args, out, model_id, revision, scheduler) -> None:
    """Items already in the folder must have been made with the same generation arguments: a rerun with another
    --method (or any other argument) into the same --out is refused, naming the first such item (mixing two
    settings in one folder would make its manifest lie)."""
    done = finished_rows(out)
    for item in items:
        row = done.get(item.id)
        if row is None:
            continue
        kw = key_arguments(kind, item, args)
        key = item_key(kind, item, kw, model_id, revision, scheduler)
        if row.get("key") != key:
            before = row.get("arguments", {})
            changed = sorted(k for k in set(before) | set(kw) if before.get(k) != kw.get(k))
            what = ", ".join(f"{k} {before.get(k)!r} there, {kw.get(k)!r} now" for k in changed[:3]) or "model"
            raise CLIError(
                f"{out} already holds {item.id} made with other generation arguments ({what}); use another --out "
                "or remove that folder's items."
            )


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    kind = args.kind
    demo = args.model is None
    lines = parse_prompt_file(args.prompts, kind, args.allow_absolute_paths)
    seeds = parse_seeds(args.seeds)
    base = _defaults(kind, args, demo)
    items = build_items(lines, seeds, base)
    for item in items:
        method = item.args["method"]
        allowed = PANORAMA_METHODS if kind == "panorama" else VIDEO_METHODS
        if method not in allowed:
            raise CLIError(f"item {item.id}: method must be one of {allowed}, got {method!r}.")
        check_generation_args(item.args, lambda name, item=item: f"item {item.id}: {name}")
    _check_out(args.out)
    check_device(args.device)
    import torch
    from accelerate import PartialState

    from cdgs_gen import join_process_group

    # the launcher's process group (gloo on the CPU, NCCL for CUDA) is joined first; accelerate then adopts it
    join_process_group(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    state = PartialState(cpu=args.device == "cpu")
    if args.parallel != "items" and state.num_processes == 1:
        print(f"cdgs-gen: --parallel {args.parallel} on one process: nothing to split, each item runs whole.")
    pipe, model_id, revision = load_pipeline(kind, args.model, args.dtype, args.revision)
    choose_scheduler(pipe, kind, args.scheduler)
    validate(pipe, kind, items, args)
    if args.out.is_dir():
        _check_resume(kind, items, args, args.out, model_id, revision, type(pipe.scheduler).__name__)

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
        _make_out(args.out)
        clean_partials(args.out)
        clean_stale_claims(args.out)
    _collective("waiting for process 0 to prepare the output folder", state.wait_for_everyone)
    from cdgs_gen.parallel import leave_process_group

    try:
        code = _run_items(pipe, kind, items, args, state, device, model_id, revision)
    except BaseException:
        leave_process_group(wait=False)
        raise
    finally:
        remove_empty_claims(args.out)
    leave_process_group()  # after _finish_run's wait: every process leaves the group together
    return code


def _run_items(pipe, kind: str, items: list[Item], args, state, device: str, model_id: str, revision) -> int:
    """Every item not done yet: dealt to the processes (``--parallel items``) or run by all of them together."""
    ids = {item.id for item in items}
    done = finished_ids(args.out) & ids
    if done and state.is_main_process:
        print(f"cdgs-gen: resuming: {len(done)} of {len(items)} items already done.")
    if args.parallel != "items" and state.num_processes > 1:
        _run_items_together(pipe, kind, [i for i in items if i.id not in done], args, device, model_id, revision)
        return _finish_run(state, args, ids, items)
    mine = [i for i in shard(items, state.process_index, state.num_processes) if i.id not in done]
    where = f" [process {state.process_index}]" if state.num_processes > 1 else ""
    for count, item in enumerate(mine, 1):
        # one bar per item (windows x steps, the search's phase in its postfix), left on screen when done
        show = state.is_local_main_process or state.num_processes == 1
        _item_bar(pipe, f"{item.id} ({count}/{len(mine)}){where}", show)
        # claimed before it is computed, then checked again (another process may have finished it between our
        # reading the manifest and claiming): any number of processes on one folder compute each item once
        if not claim(args.out, item.id):
            continue
        if item.id in finished_ids(args.out):
            release(args.out, item.id)
            continue
        _crash_point("claimed")
        try:
            row = generate_item(pipe, kind, item, args, device, args.out, model_id, revision)
            append_manifest(args.out, row)
        except OSError as error:
            raise CLIError(f"cannot write {item.id} into {args.out}: {error.strerror or error}.") from None
        finally:
            _crash_point("appended")
            release(args.out, item.id)
    return _finish_run(state, args, ids, items)


def _item_bar(pipe, label: str, show: bool) -> None:
    """The pipeline's own progress bar is the item's bar: labelled with the item, kept on screen when it ends."""
    config = dict(getattr(pipe, "_progress_bar_config", {}))
    config.update(desc=label, leave=True)
    if not show:
        config["disable"] = True
    pipe.set_progress_bar_config(**config)


def _finish_run(state, args, ids, items) -> int:
    _collective("waiting for every process to finish", state.wait_for_everyone)
    if state.is_main_process:
        count = len(finished_ids(args.out) & ids)
        print(f"cdgs-gen: {count} of {len(items)} items in {args.out / MANIFEST}")
    return 0


def _run_items_together(pipe, kind: str, todo: list[Item], args, device: str, model_id: str, revision) -> None:
    """``--parallel candidates|windows``: every process takes part in every item, one item at a time. Process 0
    claims each item (other jobs may share the folder), tells the others whether to run it, and writes it."""
    import torch.distributed as dist

    main = _rank() == 0
    for count, item in enumerate(todo, 1):
        _item_bar(pipe, f"{item.id} ({count}/{len(todo)}) [--parallel {args.parallel}]", main)  # process 0's bar
        go = [None]
        claimed = False
        try:
            if main:
                claimed = go[0] = claim(args.out, item.id)
                if go[0] and item.id in finished_ids(args.out):
                    go[0] = False
            _collective(f"agreeing on item {item.id}", lambda: dist.broadcast_object_list(go, src=0))
            if not go[0]:
                continue
            row = generate_item(pipe, kind, item, args, device, args.out, model_id, revision)
            _crash_point("item-generated")  # process 0 writes the manifest line while the others go on
            if main:
                append_manifest(args.out, row)
        except OSError as error:
            raise CLIError(f"cannot write {item.id} into {args.out}: {error.strerror or error}.") from None
        finally:  # a failed item (a lost peer included) releases its claim
            if claimed:
                release(args.out, item.id)


def _collective(what: str, run):
    """One collective of the CLI; a lost peer becomes the one-line "process group broke" error."""
    from cdgs_gen.parallel import ProcessGroupBroke

    try:
        return run()
    except ProcessGroupBroke:
        raise
    except Exception as error:  # gloo / NCCL: RuntimeError, DistBackendError, DistNetworkError
        raise ProcessGroupBroke(
            f"process {_rank()} of {_world_size()}: the process group broke while {what}; another process failed or "
            f"exited: its own error is reported above by the launcher. ({type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''})"
        ) from None


def _rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _world_size() -> int:
    import torch.distributed as dist

    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["app"]:  # the web page (an optional extra): cdgs_gen.app
        from cdgs_gen.app import main as app_main

        return app_main(argv[1:])
    from cdgs_gen.parallel import ProcessGroupBroke

    try:
        return run(argv)
    except SystemExit as exit_:  # argparse: --help (0) or a one-line usage error (2)
        return int(exit_.code or 0)
    except CLIError as error:
        print(f"cdgs-gen: error: {error}", file=sys.stderr)
        return 2
    except ProcessGroupBroke as error:  # a lost peer, in the CLI's collectives or the search's
        print(f"cdgs-gen: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
