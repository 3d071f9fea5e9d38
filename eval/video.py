"""torchmetrics classes of VBench's video dimensions (and the frame CLIP score), over
:mod:`cdgs_gen.eval.functional.video`.

Each ``update(video, ...)`` takes one `(F, 3, H, W)` video (uint8, or float in [0, 1]); ``compute()`` is the mean
over every update (and every process, under torch.distributed) with VBench's weighting: subject and background
consistency weigh a video by its F - 1 frame pairs (VBench's ``sim / cnt`` over all pairs of all videos), the other
dimensions weigh every video once. ``forward`` returns the video's value.
"""

from __future__ import annotations

import torch

from .backbones import load_aesthetic_head, load_clip, load_dino, load_hf_clip, load_musiq, load_raft, load_viclip
from .functional.video import (
    IMAGING_QUALITY_MODES,
    aesthetic_quality,
    background_consistency,
    check_video,
    dynamic_degree,
    frame_clip_score,
    imaging_quality,
    overall_consistency,
    subject_consistency,
    temporal_flickering,
)
from .metric_base import WeightedMeanMetric


def _frame_pairs(video: torch.Tensor) -> torch.Tensor:
    return torch.tensor([check_video(video).shape[0] - 1], dtype=torch.float64)


class TemporalFlickering(WeightedMeanMetric):
    """(255 - mean |f_{t+1} - f_t|) / 255 on uint8 frames; no model."""

    higher_is_better = True

    def update(self, video: torch.Tensor) -> None:
        self._accumulate(temporal_flickering(video))


class SubjectConsistency(WeightedMeanMetric):
    """DINO ViT-B/16 CLS features of ``dino_transform`` frames (``dino``: a module mapping normalised frames to
    `(F, D)`); weighted by frame pairs."""

    higher_is_better = True
    backbone_names = ("dino",)

    def __init__(self, dino=None, allow_random_weights: bool = False, **kwargs):
        super().__init__(**kwargs)
        self._backbone("dino", dino, load_dino, allow_random_weights, "DINO")

    def update(self, video: torch.Tensor) -> None:
        self._accumulate(subject_consistency(video, self.dino), _frame_pairs(video))


class BackgroundConsistency(WeightedMeanMetric):
    """CLIP ViT-B/32 (QuickGELU) features of ``clip_transform`` frames, the subject formula; weighted by frame
    pairs."""

    higher_is_better = True
    backbone_names = ("clip",)

    def __init__(self, clip=None, allow_random_weights: bool = False, **kwargs):
        super().__init__(**kwargs)
        self._backbone("clip", clip, lambda: load_clip("ViT-B-32"), allow_random_weights, "CLIP ViT-B/32")

    def update(self, video: torch.Tensor) -> None:
        self._accumulate(background_consistency(video, self.clip), _frame_pairs(video))


class DynamicDegree(WeightedMeanMetric):
    """Share of videos that move (RAFT-large, VBench's sampling and thresholds). ``update(video, fps)``."""

    higher_is_better = None  # a property of the content, not a quality
    backbone_names = ("raft",)

    def __init__(self, raft=None, allow_random_weights: bool = False, **kwargs):
        super().__init__(**kwargs)
        self._backbone("raft", raft, load_raft, allow_random_weights, "RAFT")

    def update(self, video: torch.Tensor, fps: float = 8.0) -> None:
        self._accumulate(dynamic_degree(video, self.raft, fps))


class AestheticQuality(WeightedMeanMetric):
    """LAION aesthetic V1 head on CLIP ViT-L/14 features of ``clip_transform`` frames, /10, mean over frames."""

    higher_is_better = True
    backbone_names = ("clip", "head")

    def __init__(self, clip=None, head=None, allow_random_weights: bool = False, **kwargs):
        super().__init__(**kwargs)
        self._backbone("clip", clip, lambda: load_clip("ViT-L-14"), allow_random_weights, "CLIP ViT-L/14")
        self._backbone("head", head, load_aesthetic_head, allow_random_weights, "aesthetic head")

    def update(self, video: torch.Tensor) -> None:
        self._accumulate(aesthetic_quality(video, self.clip, self.head))


class ImagingQuality(WeightedMeanMetric):
    """VBench's imaging quality: MUSIQ (pyiqa, SPAQ weights) per frame, mean over frames, mean over videos, /100.
    ``mode`` is VBench's ``imaging_quality_preprocessing_mode`` (default ``"longer"``, as VBench's evaluate.py)."""

    higher_is_better = True
    backbone_names = ("musiq",)

    def __init__(self, musiq=None, mode: str = "longer", allow_random_weights: bool = False, **kwargs):
        if mode not in IMAGING_QUALITY_MODES:
            raise ValueError(f"`mode` must be one of {IMAGING_QUALITY_MODES}, got {mode!r}.")
        super().__init__(**kwargs)
        self._backbone("musiq", musiq, load_musiq, allow_random_weights, "MUSIQ")
        self.mode = mode

    def update(self, video: torch.Tensor) -> None:
        self._accumulate(imaging_quality(video, self.musiq, self.mode) / 100)


class OverallConsistency(WeightedMeanMetric):
    """VBench's overall consistency: ViCLIP cosine between 8 middle-sampled frames and the prompt, mean over videos.
    ``update(video, prompt)``."""

    higher_is_better = True
    backbone_names = ("viclip",)

    def __init__(self, viclip=None, allow_random_weights: bool = False, **kwargs):
        super().__init__(**kwargs)
        self._backbone("viclip", viclip, load_viclip, allow_random_weights, "ViCLIP")

    def update(self, video: torch.Tensor, prompt: str) -> None:
        self._accumulate(overall_consistency(video, prompt, self.viclip))


class FrameCLIPScore(WeightedMeanMetric):
    """x100 CLIP ViT-B/16 score of every frame against the prompt, mean over frames (not a VBench dimension).
    ``update(video, prompt)``."""

    higher_is_better = True
    backbone_names = ("clip",)

    def __init__(self, clip=None, allow_random_weights: bool = False, **kwargs):
        super().__init__(**kwargs)
        self._backbone("clip", clip, load_hf_clip, allow_random_weights, "CLIP ViT-B/16")

    def update(self, video: torch.Tensor, prompt: str) -> None:
        self._accumulate(frame_clip_score(video, prompt, self.clip))


__all__ = [
    "AestheticQuality",
    "BackgroundConsistency",
    "DynamicDegree",
    "FrameCLIPScore",
    "ImagingQuality",
    "OverallConsistency",
    "SubjectConsistency",
    "TemporalFlickering",
]
