"""Packages are found, not listed: each top-level layer folder installs under ``cdgs_gen`` (``pipelines/`` as
``cdgs_gen.pipelines``, ``eval/`` as ``cdgs_gen.eval``, ...), with every sub-package below it that has an
``__init__.py``. A new folder is installed without an edit here; everything else is in pyproject.toml."""

from setuptools import find_packages, setup

# the layers (docs/architecture.md): the core, then what is built on it
LAYERS = {
    "cdgs_gen": "cdgs_gen",
    "cdgs_gen.pipelines": "pipelines",
    "cdgs_gen.testing": "testing",
    "cdgs_gen.synthetic": "synthetic",
    "cdgs_gen.apps": "apps",
    "cdgs_gen.eval": "eval",
}


def layer_packages() -> list[str]:
    found = []
    for name, folder in LAYERS.items():
        found += [name] + [f"{name}.{sub}" for sub in find_packages(folder)]
    return found


if __name__ == "__main__":  # as setuptools runs it; tests import LAYERS
    setup(package_dir=LAYERS, packages=layer_packages())
