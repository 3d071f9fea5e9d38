"""Synthetic worlds with known ground truth, their model-free checkers, and the bundled demo models.

``load_demo_panorama()`` / ``load_demo_video()`` load the shipped demo pipelines offline.
"""

from __future__ import annotations

from pathlib import Path

from .worlds import (
    PANORAMA_STYLES,
    VIDEO_SUBJECTS,
    CoherenceReport,
    PanoramaWorld,
    VideoWorld,
    check_coherence,
    nll_threshold,
)

DEMO_DIR = Path(__file__).parent / "demo_models"

__all__ = [
    "DEMO_DIR",
    "PANORAMA_STYLES",
    "VIDEO_SUBJECTS",
    "CoherenceReport",
    "PanoramaWorld",
    "VideoWorld",
    "check_coherence",
    "load_demo_panorama",
    "load_demo_video",
    "nll_threshold",
]


def _load(kind: str, cls_path: str, path=None, **kwargs):
    import importlib

    folder = Path(path) if path is not None else DEMO_DIR / kind
    if not (folder / "model_index.json").is_file():
        raise FileNotFoundError(
            f"the demo {kind} model is not at {folder}; rebuild it with `python -m cdgs_gen.testing.fit_demo_models`."
        )
    # diffusers loads the closed-form components by module name only once that module has been imported
    importlib.import_module("cdgs_gen.synthetic.models")
    module, name = cls_path.rsplit(".", 1)
    pipe = getattr(importlib.import_module(module), name).from_pretrained(folder, **kwargs)
    pipe.set_progress_bar_config(leave=False)
    return pipe


def load_demo_panorama(path=None, **kwargs):
    """The bundled demo panorama pipeline (a ``CDGSPanoramaPipeline``): 64-px-high scenes in four styles
    (day, sunset, night, desert); windows 128 px wide. Use ``guidance_scale=1.0`` (the model is exact)."""
    return _load("panorama", "cdgs_gen.pipelines.pipeline_cdgs_panorama.CDGSPanoramaPipeline", path, **kwargs)


def load_demo_video(path=None, **kwargs):
    """The bundled demo video pipeline (a ``CDGSLongVideoPipeline``): 64 x 64 clips of a red, green, blue or yellow
    subject; native clip 13 frames. Use ``guidance_scale=1.0``."""
    return _load("video", "cdgs_gen.pipelines.pipeline_cdgs_long_video.CDGSLongVideoPipeline", path, **kwargs)
