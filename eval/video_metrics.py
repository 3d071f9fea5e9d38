"""VBench-style video metrics (formulas as in VBench; see REFERENCES.md): subject consistency, temporal flickering,
aesthetic quality, and the frame CLIP score. A functional form and a Metric class for each.

Videos are `(F, 3, H, W)` tensors: uint8 in [0, 255] or float in [0, 1]; VBench works on 0..255 frames.
Imaging quality (MUSIQ) is not offered yet: the maintained ``pyiqa`` package provides the architecture (and would
need its weight file offline); wiring it in is left for a later version. ViCLIP alignment is not offered either;
``frame_clip_score`` is the x100 CLIP ViT-B/16 score over frames (the scale the paper's "prompt alignment" numbers,
~25, fit). It is named for what it is: VBench's text-video dimensions use ViCLIP, which is not offered.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .backbones import load_aesthetic_head, load_clip, load_dino, resolve_backbone
from .image_metrics import _Metric, clip_score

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


def _vbench_frames(video: torch.Tensor) -> torch.Tensor:
    """The uint8 frames VBench reads from a video file (float [0, 1] frames are rounded to them)."""
    frames = check_video(video)
    return frames.round().clamp(0, 255).to(torch.uint8)


def dino_preprocess(video: torch.Tensor, size: int = 224) -> torch.Tensor:
    """VBench's ``dino_transform``: torchvision ``Resize(size, antialias=False)`` (bilinear, shorter side ``size``, the
    long side truncated as torchvision does) on uint8 frames, then /255 and ImageNet normalisation."""
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms import functional as TF

    frames = TF.resize(_vbench_frames(video), size, interpolation=InterpolationMode.BILINEAR, antialias=False)
    frames = frames.float() / 255
    mean = torch.tensor(IMAGENET_MEAN, device=frames.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=frames.device).view(1, 3, 1, 1)
    return (frames - mean) / std


def clip_preprocess(video: torch.Tensor, size: int = 224) -> torch.Tensor:
    """VBench's ``clip_transform``: ``Resize(size, BICUBIC, antialias=False)`` on uint8 frames, ``CenterCrop(size)``,
    /255 and CLIP's normalisation (not a squash of the whole frame to a square)."""
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms import functional as TF

    frames = TF.resize(_vbench_frames(video), size, interpolation=InterpolationMode.BICUBIC, antialias=False)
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


def dynamic_degree(video: torch.Tensor, raft, fps: float = 8.0) -> torch.Tensor:
    """VBench's dynamic degree of one video: 1.0 if it moves, else 0.0.

    Frames are taken every ``round(fps / 8)`` (about 8 fps); consecutive pairs, padded to a multiple of 8 (replicate,
    split as RAFT's InputPadder), go through RAFT (20 flow updates) on [-1, 1] pixels; a pair moves when its top-5 %
    flow magnitude exceeds ``max(1, 8 / fps) * 6 * min(H, W) / 256``, and the video moves when at least
    ``round(4 * n / 16)`` of its n sampled frames' pairs do (VBench's ``check_move``).
    """
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ValueError(f"`fps` must be a positive number, got {fps!r}.")
    frames = check_video(video).round()[:: max(1, round(fps / 8))]
    h, w = frames.shape[-2:]
    thres = max(1.0, 8.0 / fps) * 6.0 * (min(h, w) / 256.0)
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
    """x100 CLIP score of every frame against the prompt, mean over frames (clamped at 0 per frame)."""
    frames = check_video(video) / 255
    return clip_score(frames, [prompt] * frames.shape[0], clip).mean()


class TemporalFlickering(_Metric):
    def update(self, video: torch.Tensor) -> torch.Tensor:
        return self._add(temporal_flickering(video)[None])


class SubjectConsistency(_Metric):
    """``dino``: a module mapping normalised frames to `(F, D)` features (default DINO ViT-B/16 CLS)."""

    def __init__(self, dino=None, allow_random_weights: bool = False):
        super().__init__()
        self.dino = resolve_backbone(dino, load_dino, allow_random_weights, "DINO")

    def update(self, video: torch.Tensor) -> torch.Tensor:
        return self._add(subject_consistency(video, self.dino)[None])


class AestheticQuality(_Metric):
    def __init__(self, clip=None, head=None, allow_random_weights: bool = False):
        super().__init__()
        self.clip = resolve_backbone(clip, lambda: load_clip("ViT-L-14"), allow_random_weights, "CLIP ViT-L/14")
        self.head = resolve_backbone(head, load_aesthetic_head, allow_random_weights, "aesthetic head")

    def update(self, video: torch.Tensor) -> torch.Tensor:
        return self._add(aesthetic_quality(video, self.clip, self.head)[None])


class FrameCLIPScore(_Metric):
    def __init__(self, clip=None, allow_random_weights: bool = False):
        super().__init__()
        self.clip = resolve_backbone(clip, load_clip, allow_random_weights, "CLIP")

    def update(self, video: torch.Tensor, prompt: str) -> torch.Tensor:
        return self._add(frame_clip_score(video, prompt, self.clip)[None])
