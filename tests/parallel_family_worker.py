"""Run by ``test_parallel.py`` under ``python -m torch.distributed.run --nproc_per_node 2``: one default (CDGS) call of
every one of the seven pipeline families (``pipeline_kinds.py``: tiny random-weight components, the families' own
conditioning, packing and schedulers) on this process alone, then spread over the group in each mode; every process
saves what it got to ``<out>/rank<r>.pt``.

The tiny models are made batch-invariant here (each row of a model call is evaluated on its own, as the bundled demo
models evaluate in fixed blocks): a process of the group evaluates other batches than one process would, and on a CPU
a GEMM's rounding may depend on its batch size (``cdgs_gen/parallel.py``, "Batch invariance"). What the test then
pins is the families' own work under the split -- prompt rows, CFG halves, guidance and position tensors, packed
latents -- reaching the right rows."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))

from pipeline_kinds import KINDS  # noqa: E402

from cdgs_gen import join_process_group  # noqa: E402

NUM_CANDIDATES = 2  # one candidate per process in candidates mode


def _rows(value, n: int, k: int, listed: bool = False):
    """Row ``k`` of every tensor (in dicts, lists and tuples too) whose first dimension is the call's batch ``n``;
    with ``listed`` (a model that takes a list per row, as Z-Image's), item ``k`` of every list of ``n``."""
    if listed and isinstance(value, list) and len(value) == n:
        return value[k : k + 1]
    if isinstance(value, torch.Tensor):
        return value[k : k + 1] if value.ndim and value.shape[0] == n else value
    if isinstance(value, dict):
        return {key: _rows(v, n, k, listed) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_rows(v, n, k, listed) for v in value)
    return value


def evaluate_row_by_row(model: torch.nn.Module) -> list[int]:
    """Makes ``model`` batch-invariant: a call on n rows is n calls on one row each, concatenated. Returns the count
    of rows it evaluates (a one-element list)."""
    forward, seen = model.forward, [0]

    def row_by_row(hidden_states, *args, **kwargs):
        listed = isinstance(hidden_states, list)
        n = len(hidden_states) if listed else hidden_states.shape[0]
        seen[0] += n
        outs = [
            forward(hidden_states[k : k + 1], *_rows(args, n, k, listed), **_rows(kwargs, n, k, listed))
            for k in range(n)
        ]
        first = [out[0] if isinstance(out, tuple) else out.sample for out in outs]
        joined = [row for out in first for row in out] if listed else torch.cat(first)
        if kwargs.get("return_dict", True) is False or isinstance(outs[0], tuple):
            return (joined,)
        return type(outs[0])(sample=joined)

    model.forward = row_by_row
    return seen


def run(kind_name: str, folder: Path, parallel) -> dict:
    kind = KINDS[kind_name]
    pipe = kind.pipe(folder)
    seen = evaluate_row_by_row(getattr(pipe, "unet", None) or pipe.transformer)
    generators = [torch.Generator().manual_seed(7 + k) for k in range(NUM_CANDIDATES)]
    out = pipe(
        **kind.inputs(generator=generators, num_candidates=NUM_CANDIDATES, output_type="latent", parallel=parallel)
    )
    return {
        "latents": kind.images(out),
        "scores": out.scores,
        "evaluations": dict(out.window_evaluations),
        "rows_here": seen[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    # the heavy kinds (HunyuanVideo 1.5: the video body Wan's run covers) stay out of the two-process run
    parser.add_argument("--kinds", default=",".join(name for name, kind in KINDS.items() if not kind.slow))
    args = parser.parse_args()
    rank, world, _ = join_process_group("cpu")
    assert world == 2, "run with --nproc_per_node 2"
    results = {}
    for name in args.kinds.split(","):
        folder = args.out / f"rank{rank}-{name}"  # the tokenizers the tiny components write
        folder.mkdir(parents=True, exist_ok=True)
        results[f"{name}/one"] = run(name, folder, None)
        for mode in ("candidates", "windows"):
            results[f"{name}/{mode}"] = run(name, folder, mode)
    torch.save(results, args.out / f"rank{rank}.pt")


if __name__ == "__main__":
    main()
