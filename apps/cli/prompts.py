"""What a run is made of: prompt files (plain or jsonl, with per-line overrides and anchor files), seeds, and the
(prompt line, seed) items they make; every check here runs before a model loads."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from .errors import CLIError

# per-line overrides a .jsonl prompt file may carry, and their types
_COMMON_OVERRIDES = {
    "negative_prompt": str,
    "seed": int,
    "method": str,
    "num_candidates": int,
    "num_inference_steps": int,
    "guidance_scale": float,
    "stride": int,
    "anchor_blend": int,  # px (panorama) or frames (video) of the anchors re-rendered at their borders
    "preset": str,
    "search": dict,
}
OVERRIDES = {
    "panorama": {**_COMMON_OVERRIDES, "width": int, "height": int},
    "video": {**_COMMON_OVERRIDES, "num_frames": int},
}


# jsonl keys that name files (read relative to the prompt file), per kind; checked and read before any work
ANCHOR_KEYS = {"panorama": ("image", "image_position"), "video": ("video", "image", "keyframes")}


IMAGE_FILE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")


VIDEO_FILE_EXTS = (".mp4", ".gif", ".webm", ".mov", ".avi")


# Seeds are 32-bit (what every RNG takes); a --seeds list is at most this long (it is built in memory).
MAX_SEED = 2**32 - 1


MAX_SEEDS = 100_000


# Generation arguments that must be positive ints, and the float ones (finite, >= 0).
POSITIVE_INTS = ("width", "height", "num_frames", "num_inference_steps", "num_candidates", "stride")


NONNEGATIVE_FLOATS = ("guidance_scale",)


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
            if "search" in line.overrides and "search" in base_args:  # a line's search fields go on top of --search
                args["search"] = {**base_args["search"], **line.overrides["search"]}
            items.append(Item(f"p{line.line:04d}-s{seed}", line.prompt, seed, args))
    return items


def shard(items: list[Item], index: int, count: int) -> list[Item]:
    """The items process ``index`` of ``count`` owns: every count-th, so no item runs twice and none is lost."""
    return items[index::count]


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
