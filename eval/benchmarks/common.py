"""What every benchmark script shares: its parser, how it saves a figure, and how it seeds a population.

Seeds: candidate ``k`` of seed ``s`` draws from ``torch.Generator().manual_seed(100_000 * s + k)``. This is not the
CLI's rule (:func:`cdgs_gen.apps.cli.generate.candidate_seed`, a hash of (seed, k)): the tables under ``docs/`` were
recorded with this one, and a benchmark must reproduce its own table from the command printed beside it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from cdgs_gen.resolve import _field_value


def benchmark_parser(doc: str) -> argparse.ArgumentParser:
    """The parser of a benchmark script: its module docstring as the description, kept as written."""
    return argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def field_changes(items: list[str]) -> dict:
    """``--set field=value ...`` items -> {field: value}, each value read as the config field takes it (JSON first);
    an unknown field or a bad value raises (the scripts turn it into their usage error)."""
    return {k: _field_value(k, v) for k, _, v in (item.partition("=") for item in items)}


def seeded_generators(seeds, population: int) -> list[torch.Generator]:
    """One generator per candidate, seed-major: ``population`` candidates for each seed in ``seeds`` (an int: one
    seed; an iterable: each of them)."""
    seeds = [seeds] if isinstance(seeds, int) else list(seeds)
    return [torch.Generator().manual_seed(100_000 * s + k) for s in seeds for k in range(population)]


def save_figure(fig, path: Path, dpi: int = 110) -> str:
    """Lays the figure out, writes it and closes it; returns the path as a string (the scripts list what they
    wrote)."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return str(path)
