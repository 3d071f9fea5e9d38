"""Run by ``test_parallel.py`` under ``python -m torch.distributed.run --nproc_per_node 3``: every case of
``parallel_cases.py`` on one process (process 2, while 0 and 1 run it), on a group of two (processes 0 and 1, a
``SearchGroup`` over a sub-group) and on the group of three, in every mode each can run it in; every process saves
what it got to ``<out>/rank<r>.pt``.

``--fail-at STEP`` instead runs a call whose seeds differ on one process (refused everywhere), then one case in
which process 1 raises at that step (the failure test)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, str(Path(__file__).parent))

from parallel_cases import CASES, load_pipes, modes_for, run_case  # noqa: E402

from cdgs_gen import SearchGroup, join_process_group  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--fail-at", type=int, default=None)
    args = parser.parse_args()
    rank, world, _ = join_process_group("cpu")
    pipes = load_pipes()
    if args.fail_at is not None:
        try:  # a call whose seeds differ on one process: refused on every process, before any model call
            run_case(pipes, "panorama-best-of-3", parallel="candidates", seed=100 + (rank == 1))
        except ValueError as error:
            print(f"process {rank} refused: {error}", flush=True)

        def fail(pipe, i, t, tensors):
            if rank == 1 and i == args.fail_at:
                raise RuntimeError(f"injected failure on process {rank} at step {i}")
            return tensors

        run_case(pipes, "panorama-cdgs-overlap", parallel="candidates", callback_on_step_end=fail)
        return
    assert world == 3, "run with --nproc_per_node 3"
    pair = dist.new_group([0, 1])  # every process creates it; 0 and 1 are its members
    results = {}
    for name in args.cases.split(","):
        if rank == 2:
            results[f"{name}/1/one"] = run_case(pipes, name)
        else:
            for mode in modes_for(name, 2):
                results[f"{name}/2/{mode}"] = run_case(pipes, name, parallel=SearchGroup(mode, process_group=pair))
        for mode in modes_for(name, 3):
            results[f"{name}/3/{mode}"] = run_case(pipes, name, parallel=mode)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.save(results, args.out / f"rank{rank}.pt")


if __name__ == "__main__":
    main()
