"""Synthetic worlds with known ground truth, their model-free checkers, and the bundled demo models.

``load_demo_panorama()`` / ``load_demo_video()`` load the shipped demo pipelines offline.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

from .worlds import (
    PANORAMA_STYLES,
    SMOOTH_FLOOR_RATIO,
    VIDEO_SUBJECTS,
    CoherenceReport,
    PanoramaWorld,
    VideoWorld,
    boundary_energy,
    check_coherence,
    check_every_offset,
    nll_threshold,
    seam_cost,
    seam_ratio,
    window_gaps,
)

DEMO_DIR = Path(__file__).parent / "demo_models"

__all__ = [
    "DEMO_DIR",
    "DEMO_WORLDS",
    "PANORAMA_STYLES",
    "SMOOTH_FLOOR_RATIO",
    "VIDEO_SUBJECTS",
    "CoherenceReport",
    "PanoramaWorld",
    "VideoWorld",
    "boundary_energy",
    "check_coherence",
    "check_every_offset",
    "load_demo_panorama",
    "load_demo_video",
    "nll_threshold",
    "seam_cost",
    "seam_ratio",
    "window_gaps",
]


def _load(kind: str, cls_path: str, path=None, **kwargs):
    import importlib

    folder = Path(path) if path is not None else DEMO_DIR / kind
    if not (folder / "model_index.json").is_file():
        script = "train_demo_models" if kind.endswith("_trained") else "fit_demo_models"
        raise FileNotFoundError(
            f"the demo {kind} model is not at {folder}; rebuild it with `python -m cdgs_gen.testing.{script}`."
        )
    # diffusers loads the closed-form components by module name only once that module has been imported
    importlib.import_module("cdgs_gen.synthetic.models")
    module, name = cls_path.rsplit(".", 1)
    with demo_load_quiet():
        pipe = getattr(importlib.import_module(module), name).from_pretrained(folder, **kwargs)
    pipe.set_progress_bar_config(leave=False)
    return pipe


# diffusers' warnings that say nothing about a demo model: its closed-form components are not the parent's classes
# ("Expected types for text_encoder ...") and it has no safety checker. Real checkpoints keep them.
_DEMO_NOISE = ("diffusers.pipelines.pipeline_utils", "diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion")


@contextlib.contextmanager
def demo_load_quiet():
    """Raises the loggers of :data:`_DEMO_NOISE` to ERROR while a demo pipeline loads or is built."""
    loggers = [logging.getLogger(name) for name in _DEMO_NOISE]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


DEMO_WORLDS = ("default", "smooth")


def _check_world(world: str) -> None:
    if world not in DEMO_WORLDS:
        raise ValueError(f"`world` must be one of {DEMO_WORLDS}, got {world!r}.")


def _exact(kind: str):
    # the smooth worlds' exact models are built from the worlds' own moments in about a second, not shipped
    from cdgs_gen.synthetic import fit_demo_models

    if kind == "panorama":
        pipe = fit_demo_models.build_panorama_pipeline(world=PanoramaWorld().smooth(), exact=True)
    else:
        pipe = fit_demo_models.build_video_pipeline(world=VideoWorld().smooth(), exact=True)
    pipe.set_progress_bar_config(leave=False)
    return pipe


def _pick(kind: str, world: str, trained: bool, schedule: str = "diffusion") -> str | None:
    """The shipped folder to load, or None for the smooth world's exact model (built in process)."""
    _check_world(world)
    if trained and world != "smooth":
        raise ValueError(f"`trained=True` is shipped for world='smooth' only, got world={world!r}.")
    if trained:
        return f"{kind}_smooth_flow_trained" if schedule == "flow" else f"{kind}_smooth_trained"
    return None if world == "smooth" else kind


DEMO_SCHEDULES = ("diffusion", "flow")
FLOW_SHIFT = 3.0  # SD3's and Wan 480p's static shift


def as_flow_matching(pipe, shift: float = FLOW_SHIFT):
    """The same demo pipeline as a flow-matching one: its closed-form model answers with the velocity of the same
    mixture (``prediction_type="flow_prediction"``) and the scheduler becomes ``FlowMatchEulerDiscreteScheduler``
    with a static ``shift``, as SD3 and Wan configure it. A trained network cannot change what it predicts: it is
    refused (the flow-trained ones ship with their flow scheduler)."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    from .models import _WindowGaussianMixture

    model = pipe.unet if hasattr(pipe, "unet") else pipe.transformer
    if not isinstance(model, _WindowGaussianMixture):
        raise ValueError(
            f"`schedule='flow'` needs a closed-form demo model; {type(model).__name__} was trained to predict "
            f"{model.config.get('prediction_type', 'epsilon') if hasattr(model.config, 'get') else 'epsilon'}."
        )
    model.register_to_config(prediction_type="flow_prediction")
    pipe.scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=model.config.num_train_timesteps, shift=shift)
    return pipe


def _check_schedule(schedule: str, trained: bool) -> None:
    if schedule not in DEMO_SCHEDULES:
        raise ValueError(f"`schedule` must be one of {DEMO_SCHEDULES}, got {schedule!r}.")


def _as_schedule(pipe, schedule: str, trained: bool):
    """The exact models become flow-matching ones on request; a trained folder already is what it was trained as."""
    return as_flow_matching(pipe) if schedule == "flow" and not trained else pipe


def load_demo_panorama(
    path=None, world: str = "default", trained: bool = False, schedule: str = "diffusion", **kwargs
):
    """The bundled demo panorama pipeline (a ``CDGSPanoramaPipeline``): 64-px-high scenes in four styles
    (day, sunset, night, desert); windows 128 px wide. Use ``guidance_scale=1.0`` (the model is exact).

    ``world="smooth"``: the exact model of :meth:`PanoramaWorld().smooth() <GaussianWorld.smooth>` (the noise floor's
    variance / 100), built in process; with ``trained=True`` a ``UNet2DConditionModel`` trained on that world
    (``python -m cdgs_gen.synthetic.train_demo_models``), loaded with ``from_pretrained``.

    ``schedule="flow"``: the same world's exact model as a flow-matching model on ``FlowMatchEulerDiscreteScheduler``
    (:func:`as_flow_matching`); with ``trained=True`` the network trained as a flow-matching model on the smooth
    world (``train_demo_models --parameterisation flow``)."""
    _check_schedule(schedule, trained)
    folder = _pick("panorama", world, trained, schedule)
    if folder is None:
        pipe = _exact("panorama")
    else:
        pipe = _load(folder, "cdgs_gen.pipelines.pipeline_cdgs_panorama.CDGSPanoramaPipeline", path, **kwargs)
    return _as_schedule(pipe, schedule, trained)


def load_demo_video(path=None, world: str = "default", trained: bool = False, schedule: str = "diffusion", **kwargs):
    """The bundled demo video pipeline (a ``CDGSLongVideoPipeline``): 64 x 64 clips of a red, green, blue or yellow
    subject; native clip 13 frames. Use ``guidance_scale=1.0``. ``world`` and ``trained`` as in
    :func:`load_demo_panorama` (the trained model is a ``CogVideoXTransformer3DModel``), and so is ``schedule``."""
    _check_schedule(schedule, trained)
    folder = _pick("video", world, trained, schedule)
    if folder is None:
        pipe = _exact("video")
    else:
        pipe = _load(folder, "cdgs_gen.pipelines.pipeline_cdgs_long_video.CDGSLongVideoPipeline", path, **kwargs)
    return _as_schedule(pipe, schedule, trained)
