"""Reading what ``cdgs-eval`` scores: a panorama as `(3, H, W)` floats, a video as `(F, 3, H, W)` uint8 frames, a
video's frame rate; an unreadable file is a ValueError naming it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image


def load_image(path: Path) -> torch.Tensor:
    """`(3, H, W)` float in [0, 1]. A file PIL cannot read (corrupt, truncated, not an image) is a ValueError naming
    it."""
    try:
        with Image.open(path) as img:
            return torch.from_numpy(np.asarray(img.convert("RGB")).copy()).permute(2, 0, 1).float() / 255
    except (OSError, SyntaxError, ValueError) as error:  # PIL raises these for unreadable / truncated files
        raise ValueError(f"{path}: not a readable image ({type(error).__name__}: {error}).") from None


def load_video(path: Path) -> torch.Tensor:
    """`(F, 3, H, W)` uint8 (imageio; MP4 through imageio-ffmpeg)."""
    import imageio.v3 as iio

    try:
        frames = iio.imread(path)
    except Exception as error:  # imageio's plugins raise assorted types for unreadable files
        raise ValueError(f"{path}: not a readable video ({type(error).__name__}: {error}).") from None
    if frames.ndim == 3:  # a single frame
        frames = frames[None]
    return torch.from_numpy(np.ascontiguousarray(frames[..., :3])).permute(0, 3, 1, 2)


def video_fps(path: Path) -> float:
    """The frame rate a video file declares (8.0, CogVideoX's, when it declares none)."""
    import imageio.v3 as iio

    try:
        fps = iio.immeta(path).get("fps")
    except Exception:  # a format without metadata
        fps = None
    return float(fps) if isinstance(fps, (int, float)) and fps > 0 else 8.0
