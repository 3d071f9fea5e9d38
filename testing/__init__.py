"""Test and demo fixtures, kept apart from the library as diffusers keeps ``testing_utils``.

- :mod:`cdgs_gen.testing.tiny_components`: tiny random-weight Stable Diffusion, SDXL and CogVideoX components built
  from configs in-process, with locally built tokenizers (tests, examples and the cost benchmarks run on them).
- :func:`load_checkpoint_config`: the shipped config.json values of the real checkpoints users load
  (``testing/checkpoints/<name>.json``), to build the real architectures with random weights or on the meta
  device.
It sits on the pipelines (it builds diffusers and transformers models); the synthetic layer's demo models use its
tokenizers and schedulers, and nothing in the core imports it.
"""

from __future__ import annotations

import json
from pathlib import Path

CHECKPOINTS = Path(__file__).parent / "checkpoints"


def checkpoint_names() -> list[str]:
    """The real checkpoints whose configs ship here (``sd15``, ``sd2_base``, ``cogvideox_2b``, ...)."""
    return sorted(p.stem for p in CHECKPOINTS.glob("*.json"))


def load_checkpoint_config(name: str) -> dict:
    """The shipped config.json values of a real checkpoint: its scheduler, UNet or transformer and VAE, as the hub has
    them."""
    path = CHECKPOINTS / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"`name` must be one of {checkpoint_names()}, got {name!r}.")
    return json.loads(path.read_text())


__all__ = ["CHECKPOINTS", "checkpoint_names", "load_checkpoint_config"]
