"""Run under ``python -m torch.distributed.run --nproc_per_node P`` by ``test_parallel.py``: every case of
``parallel_cases.py`` in every mode the group can run it in; each process saves what it got to ``<out>/rank<r>.pt``.

``--fail-at STEP`` instead runs one case and makes process 1 raise at that step (the failure test)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))

from parallel_cases import CASES, load_pipes, modes_for, run_case  # noqa: E402

from cdgs_gen import join_process_group  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--fail-at", type=int, default=None)
    args = parser.parse_args()
    rank, world, _ = join_process_group("cpu")
    pipes = load_pipes()
    if args.fail_at is not None:
        try:  # first a call whose seeds differ on one process: refused on every process, before any model call
            run_case(pipes, "panorama-best-of-3", parallel="candidates", seed=100 + (rank == 1))
        except ValueError as error:
            print(f"process {rank} refused: {error}", flush=True)

        def fail(pipe, i, t, tensors):
            if rank == 1 and i == args.fail_at:
                raise RuntimeError(f"injected failure on process {rank} at step {i}")
            return tensors

        run_case(pipes, "panorama-cdgs-overlap", parallel="candidates", callback_on_step_end=fail)
        return
    results = {}
    for name in args.cases.split(","):
        for mode in modes_for(name, world):
            start = time.perf_counter()
            results[f"{name}/{mode}"] = run_case(pipes, name, parallel=mode)
            results[f"{name}/{mode}"]["seconds"] = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    torch.save(results, args.out / f"rank{rank}.pt")


if __name__ == "__main__":
    main()
