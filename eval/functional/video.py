"""VBench's video dimensions, functional forms (formulas and preprocessing as in VBench's code; see REFERENCES.md and
the README's protocol table): subject and background consistency, temporal flickering, dynamic degree, aesthetic and
imaging quality, overall consistency (ViCLIP), and the frame CLIP score. Their torchmetrics classes (same names in
CamelCase) are in :mod:`cdgs_gen.eval.video`.

Videos are `(F, 3, H, W)` tensors: uint8 in [0, 255] or float in [0, 1]; VBench reads the uint8 frames a file holds,
so float frames are rounded to those values first. Then each dimension follows VBench's own dtype path: its
``load_video`` returns ``torch.Tensor(frames)``, float32 0..255, so subject and background consistency, aesthetic and
imaging quality resize the floats (no rounding, bicubic overshoot kept); overall consistency reads frames through
decord's torch bridge, uint8, so its resize works on uint8 (rounded, clamped).

Motion smoothness is not offered: VBench measures it with AMT frame interpolation, which no maintained package
provides, and a stand-in under its name would be a different number.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .image import clip_score

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def check_video(video: torch.Tensor, name: str = "video") -> torch.Tensor:
    """Validates `(F, 3, H, W)` uint8 or [0, 1] float frames (F >= 2); returns float frames in [0, 255]."""
    if not isinstance(video, torch.Tensor) or video.ndim != 4 or video.shape[1] != 3 or video.shape[0] < 2:
        shape = tuple(video.shape) if isinstance(video, torch.Tensor) else type(video).__name__
        raise ValueError(f"`{name}` must be a (F >= 2, 3, H, W) tensor, got {shape}.")
    if video.dtype == torch.uint8:
        return video.float()
    low, high = float(video.min()), float(video.max())
    if low < -1e-3 or high > 1 + 1e-3:
        raise ValueError(f"`{name}` must be uint8 or float in [0, 1], got float values in [{low:.3f}, {high:.3f}].")
    return video.float() * 255


def temporal_flickering(video: torch.Tensor) -> torch.Tensor:
    """(255 - mean_t mean |f_{t+1} - f_t|) / 255 on 0..255 frames; 1.0 for a still video."""
    frames = check_video(video).round()  # VBench compares uint8 frames
    mean_abs = (frames[1:] - frames[:-1]).abs().mean()
    return (255 - mean_abs) / 255


def consistency_from_features(features: torch.Tensor) -> torch.Tensor:
    """VBench's subject consistency of `(F, D)` frame features:
    1/(F-1) sum_{i>=1} (max(0, cos(f_i, f_{i-1})) + max(0, cos(f_i, f_0))) / 2."""
    f = F.normalize(features.float(), dim=-1)
    prev = (f[1:] * f[:-1]).sum(-1).clamp(min=0)
    first = (f[1:] * f[:1]).sum(-1).clamp(min=0)
    return ((prev + first) / 2).mean()


VBENCH_DTYPES = ("float32", "uint8")


def _vbench_frames(video: torch.Tensor, dtype: str = "float32") -> torch.Tensor:
    """The frames VBench hands its transforms: the file's uint8 values (float [0, 1] frames rounded to them), as
    float32 (``load_video``'s ``torch.Tensor(frames)``) or uint8 (decord's torch bridge)."""
    if dtype not in VBENCH_DTYPES:
        raise ValueError(f"`dtype` must be one of {VBENCH_DTYPES}, got {dtype!r}.")
    frames = check_video(video).round().clamp(0, 255)
    return frames if dtype == "float32" else frames.to(torch.uint8)


def dino_preprocess(video: torch.Tensor, size: int = 224) -> torch.Tensor:
    """VBench's ``dino_transform`` on ``load_video``'s float32 frames: torchvision ``Resize(size, antialias=False)``
    (bilinear, shorter side ``size``, the long side truncated as torchvision does), /255, ImageNet normalisation."""
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms import functional as TF

    frames = TF.resize(_vbench_frames(video), size, interpolation=InterpolationMode.BILINEAR, antialias=False)
    frames = frames.float() / 255
    mean = torch.tensor(IMAGENET_MEAN, device=frames.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=frames.device).view(1, 3, 1, 1)
    return (frames - mean) / std


def clip_preprocess(video: torch.Tensor, size: int = 224, dtype: str = "float32") -> torch.Tensor:
    """VBench's ``clip_transform``: ``Resize(size, BICUBIC, antialias=False)``, ``CenterCrop(size)``, /255 and CLIP's
    normalisation (not a squash of the whole frame to a square), on float32 frames (``load_video``: background
    consistency, aesthetic quality) or uint8 ones (``dtype="uint8"``: overall consistency's decord frames)."""
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms import functional as TF

    frames = TF.resize(_vbench_frames(video, dtype), size, interpolation=InterpolationMode.BICUBIC, antialias=False)
    frames = TF.center_crop(frames, [size, size]).float() / 255
    mean = torch.tensor(CLIP_MEAN, device=frames.device).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD, device=frames.device).view(1, 3, 1, 1)
    return (frames - mean) / std


def subject_consistency(video: torch.Tensor, dino) -> torch.Tensor:
    """Subject consistency with a DINO-style backbone: `(F, 3, H, W)` -> scalar in [0, 1]."""
    with torch.no_grad():
        features = dino(dino_preprocess(video).to(next(dino.parameters()).device))
    return consistency_from_features(features)


def background_consistency(video: torch.Tensor, clip) -> torch.Tensor:
    """VBench's background consistency: CLIP ViT-B/32 (QuickGELU) image features of frames preprocessed by
    ``clip_transform``, and the subject-consistency formula on them. `(F, 3, H, W)` -> scalar in [0, 1]."""
    pixels = clip_preprocess(video, getattr(clip, "image_size", 224))
    with torch.no_grad():
        features = clip.encode_normalized(pixels)
    return consistency_from_features(features)


def flow_magnitude_score(flow: torch.Tensor) -> float:
    """VBench's per-pair motion score: the mean of the top 5 % optical-flow magnitudes of a `(1, 2, H, W)` flow."""
    rad = flow[0].float().norm(dim=0).flatten()
    cut = int(rad.numel() * 0.05)
    return float(rad.sort(descending=True).values[:cut].mean())


# torchvision's RAFT downsamples by 8 and its correlation pyramid needs feature maps of at least 16 x 16
RAFT_MIN_SIDE = 128


def check_raft_size(height: int, width: int, where: str = "video") -> None:
    """Refuses frames torchvision's RAFT cannot run (under 128 px on a side once padded to a multiple of 8)."""
    padded = (height + (-height) % 8, width + (-width) % 8)
    if min(padded) < RAFT_MIN_SIDE:
        raise ValueError(
            f"{where}: dynamic_degree needs frames of at least {RAFT_MIN_SIDE} px on each side for torchvision's "
            f"RAFT, got {height} x {width}; VBench's vendored RAFT runs smaller frames, so its number cannot be "
            f"reproduced here: upscale the video or leave dynamic_degree out of --metrics."
        )


def dynamic_degree(video: torch.Tensor, raft, fps: float = 8.0) -> torch.Tensor:
    """VBench's dynamic degree of one video: 1.0 if it moves, else 0.0.

    Frames are taken every ``round(fps / 8)`` (about 8 fps); consecutive pairs, padded to a multiple of 8 (replicate,
    split as RAFT's InputPadder), go through RAFT (20 flow updates) on [-1, 1] pixels; a pair moves when its top-5 %
    flow magnitude exceeds ``6 * min(H, W) / 256``, and the video moves when at least ``round(4 * n / 16)`` of its n
    sampled frames' pairs do (VBench's ``check_move``). The threshold is VBench's current one: a ``max(1, 8 / fps)``
    factor it added for low frame rates was removed ten days later.

    Raises:
        ValueError: if the frames, padded, are under :data:`RAFT_MIN_SIDE` px on a side (torchvision's RAFT cannot
            build its correlation pyramid there; VBench's vendored RAFT can, so its number is not reproducible).
    """
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ValueError(f"`fps` must be a positive number, got {fps!r}.")
    frames = check_video(video).round()[:: max(1, round(fps / 8))]
    h, w = frames.shape[-2:]
    check_raft_size(h, w)
    thres = 6.0 * (min(h, w) / 256.0)
    count_num = round(4 * (len(frames) / 16.0))
    pad_h, pad_w = (-h) % 8, (-w) % 8
    pad = (pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2)
    device = next(raft.parameters()).device
    moving = 0
    with torch.no_grad():
        for a, b in zip(frames[:-1], frames[1:]):
            pair = F.pad(torch.stack([a, b]).to(device), pad, mode="replicate") / 255 * 2 - 1
            flow = raft(pair[:1], pair[1:], num_flow_updates=20)[-1]
            if flow_magnitude_score(flow) > thres:
                moving += 1
            if moving >= count_num:
                return torch.tensor(1.0)
    return torch.tensor(0.0)


def aesthetic_quality(video: torch.Tensor, clip, head) -> torch.Tensor:
    """LAION aesthetic V1 on L2-normalised CLIP ViT-L/14 image features of VBench-preprocessed frames, /10, mean over
    frames."""
    pixels = clip_preprocess(video, clip.image_size)  # VBench's preprocessing, not ClipBackbone's square resize
    with torch.no_grad():
        features = F.normalize(clip.encode_normalized(pixels).float(), dim=-1)
        return (head(features).squeeze(-1) / 10).mean()


def frame_clip_score(video: torch.Tensor, prompt: str, clip) -> torch.Tensor:
    """x100 CLIP score of every frame against the prompt, mean over frames (clamped at 0 per frame). Not a VBench
    dimension (VBench's text-video dimensions use ViCLIP: :func:`overall_consistency`); the scale the paper's "prompt
    alignment" numbers (~25) fit."""
    frames = check_video(video) / 255
    return clip_score(frames, [prompt] * frames.shape[0], clip).mean()


IMAGING_QUALITY_MODES = ("longer", "shorter", "shorter_centercrop", "None")


def imaging_quality_preprocess(video: torch.Tensor, mode: str = "longer") -> torch.Tensor:
    """VBench's imaging-quality ``transform`` on uint8 frames: ``"longer"`` (VBench's default) resizes a frame whose
    longer side exceeds 512 so that it is 512 (bilinear, antialias off, each side ``int(scale * side)``);
    ``"shorter"`` does that to the shorter side, ``"shorter_centercrop"`` then centre-crops 512; ``"None"`` keeps the
    size. Returns float frames in [0, 1]."""
    if mode not in IMAGING_QUALITY_MODES:
        raise ValueError(f"`mode` must be one of {IMAGING_QUALITY_MODES}, got {mode!r}.")
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms import functional as TF

    frames = _vbench_frames(video)
    h, w = frames.shape[-2:]
    side = max(h, w) if mode == "longer" else min(h, w)
    if mode != "None" and side > 512:
        scale = 512.0 / side
        size = [int(scale * h), int(scale * w)]
        frames = TF.resize(frames, size, interpolation=InterpolationMode.BILINEAR, antialias=False)
        if mode == "shorter_centercrop":
            frames = TF.center_crop(frames, [512, 512])
    return frames.float() / 255


def imaging_quality(video: torch.Tensor, musiq, mode: str = "longer") -> torch.Tensor:
    """VBench's imaging quality of one video: MUSIQ (pyiqa's, SPAQ weights) of every preprocessed frame, one frame at a
    time, mean over frames, on MUSIQ's 0-100 scale. VBench reports the mean over videos divided by 100 (the class
    :class:`cdgs_gen.eval.video.ImagingQuality` does)."""
    frames = imaging_quality_preprocess(video, mode)
    device = next(musiq.parameters()).device
    with torch.no_grad():
        scores = [float(musiq(frame[None].to(device))) for frame in frames]
    return torch.tensor(scores, dtype=torch.float64).mean()


def middle_frame_indices(length: int, count: int = 8) -> list[int]:
    """VBench's ``get_frame_indices(sample="middle")``: the middle frame of each of ``count`` equal intervals (a
    video shorter than ``count`` frames gives all its frames, padded with the last)."""
    samples = min(count, length)
    edges = np.linspace(0, length, samples + 1).astype(int)
    indices = [(int(a) + int(b) - 1) // 2 for a, b in zip(edges[:-1], edges[1:])]
    return indices + [indices[-1]] * (count - len(indices))


def overall_consistency(video: torch.Tensor, prompt: str, viclip) -> torch.Tensor:
    """VBench's overall consistency of one video: the cosine between ViCLIP's embedding of 8 middle-sampled frames
    (``clip_transform(224)``) and its embedding of the prompt (raw cosine, about 0.2-0.3; VBench averages it over
    videos)."""
    frames = check_video(video)
    pixels = clip_preprocess(frames[middle_frame_indices(frames.shape[0])] / 255, 224, dtype="uint8")
    device = next(viclip.parameters()).device
    with torch.no_grad():
        video_features = F.normalize(viclip.encode_vision(pixels[None].to(device)).float(), dim=-1)
        text_features = F.normalize(viclip.encode_text([prompt]).float(), dim=-1)
    return (video_features @ text_features.T)[0, 0]
