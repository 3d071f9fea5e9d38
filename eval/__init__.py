"""cdgs_gen.eval: the metrics and ``cdgs-eval`` (installed from the top-level ``eval/`` folder).

Laid out as torchmetrics is: :mod:`cdgs_gen.eval.functional` holds the functional forms, :mod:`cdgs_gen.eval.image`
and :mod:`cdgs_gen.eval.video` the ``torchmetrics.Metric`` classes of the same names, :mod:`cdgs_gen.eval.backbones`
the weight loaders. ``cdgs-eval`` is :mod:`cdgs_gen.eval.evaluate`, the protocol table :mod:`cdgs_gen.eval.protocol`;
benchmark scripts live in :mod:`cdgs_gen.eval.benchmarks`.
"""

from .image import IntraLPIPS, IntraStyleLoss, PanoramaCLIPScore
from .video import (
    AestheticQuality,
    BackgroundConsistency,
    DynamicDegree,
    FrameCLIPScore,
    ImagingQuality,
    OverallConsistency,
    SubjectConsistency,
    TemporalFlickering,
)

__all__ = [
    "AestheticQuality",
    "BackgroundConsistency",
    "DynamicDegree",
    "FrameCLIPScore",
    "ImagingQuality",
    "IntraLPIPS",
    "IntraStyleLoss",
    "OverallConsistency",
    "PanoramaCLIPScore",
    "SubjectConsistency",
    "TemporalFlickering",
]
