"""The views the panorama metrics score, fitted to the panoramas, and the size checks made before any backbone loads.

SyncDiffusion's protocol takes 512-px views of its 512-px-high panoramas: views as high as the panorama, at a stride
of one view. ``cdgs-eval`` does the same at any height when ``--crop`` / ``--stride`` are left out (the bundled demo
writes 64 x 512 panoramas: 64-px views), so the protocol's numbers and the demo's both come out of the defaults. A
value the user gives that cannot fit a panorama is refused in one message naming the file, every metric it breaks
and a value that fits."""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from .functional.image import crop_starts


def image_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as img:  # the header only
        return img.height, img.width


def fit_views(items, settings) -> set[str]:
    """Fills ``settings.crop`` / ``settings.stride`` left as None: the crop is the smallest panorama side (the
    panoramas' height), the stride one crop. Returns the names the user gave (``{"crop", "stride"}`` or part)."""
    given = {name for name in ("crop", "stride") if getattr(settings, name) is not None}
    for name in given:
        value = getattr(settings, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"`{name}` (--{name}) must be an int >= 1, got {value!r}.")
    sides = [min(image_size(item.path)) for item in items if item.kind == "panorama"]
    if settings.crop is None:
        settings.crop = min(sides) if sides else 512
    if settings.stride is None:
        settings.stride = settings.crop
    return given


def view_problems(h: int, w: int, crop: int, stride: int, settings) -> list[str]:
    """What each requested view metric cannot do on an ``h`` x ``w`` panorama with these views (empty: all fit).
    Intra-LPIPS and Intra-Style-L compare pairs of views; the random Mean-CLIP-S view needs a wider panorama."""
    problems = []
    if "clip_score" in settings.metrics and settings.clip_views == "random" and (h < crop or w <= crop):
        problems.append(f"clip_score's random {crop}-px view needs a panorama at least {crop} px high and wider")
    for metric in ("intra_lpips", "intra_style"):
        if metric not in settings.metrics:
            continue
        if h < crop or w < crop:
            problems.append(f"{metric}'s {crop}-px views are larger than the panorama")
            continue
        vh, vw = h, w  # Intra-Style-L first resizes the short side to the crop
        if metric == "intra_style":
            vh, vw = (crop, round(w * crop / h)) if h <= w else (round(h * crop / w), crop)
        if len(crop_starts(vh, crop, stride)) * len(crop_starts(vw, crop, stride)) < 2:
            problems.append(f"{metric} compares pairs of views and {crop}-px views at stride {stride} give one")
    return problems


def _fitting(h: int, w: int, settings) -> tuple[int, int] | None:
    """Views that fit this panorama: its short side, then halves of it."""
    crop = min(h, w)
    while crop >= 1:
        for stride in (crop, max(1, crop // 2)):
            if not view_problems(h, w, crop, stride, settings):
                return crop, stride
        crop //= 2
    return None


def check_panorama_sizes(items, settings, given: set[str] = frozenset()) -> None:
    """Refuses, before any backbone loads, a panorama the requested view metrics cannot score: one message naming
    the file, every metric the views break and views that fit."""
    for item in items:
        if item.kind != "panorama":
            continue
        h, w = image_size(item.path)
        problems = view_problems(h, w, settings.crop, settings.stride, settings)
        if not problems:
            continue
        views = " ".join(f"--{name} {getattr(settings, name)}" for name in ("crop", "stride") if name in given)
        views = views or f"views as high as the panorama ({settings.crop} px, stride {settings.stride})"
        side = min(h, w)
        fit = _fitting(h, w, settings)
        if fit is None:
            hint = "no view size fits it: leave the view metrics out (--metrics)"
        elif given and not view_problems(h, w, side, side, settings):
            hint = f"leave --crop / --stride out (views as high as the panorama, {side} px) or pass values that fit"
        else:
            hint = f"pass views that fit, e.g. --crop {fit[0]} --stride {fit[1]}"
        raise ValueError(f"{item.path}: a {h}x{w} px panorama cannot take {views}: {'; '.join(problems)}; {hint}.")


def check_video_sizes(items, settings) -> None:
    """Refuses, before any backbone loads, a video whose frames torchvision's RAFT cannot run (dynamic degree)."""
    if "dynamic_degree" not in settings.metrics:
        return
    import imageio.v3 as iio

    from .functional.video import check_raft_size

    for item in items:
        if item.kind != "video":
            continue
        try:
            h, w = iio.improps(item.path).shape[-3:-1]
        except Exception as error:  # imageio's plugins raise assorted types for unreadable files
            raise ValueError(f"{item.path}: not a readable video ({type(error).__name__}: {error}).") from None
        check_raft_size(int(h), int(w), str(item.path))
