"""One generation spread over 2 or 3 processes (torch.distributed, gloo on the CPU, launched as users launch it):
panoramas and videos of the demo models bit-identical to one process for every method with pruning, in both
modes; the work really split; a failing process stops the group with a clear error; the CLI's --parallel."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import free_port
from parallel_cases import CASES, load_pipes, modes_for, run_case

from cdgs_gen import SearchGroup
from cdgs_gen.apps import cli

WORKER = Path(__file__).parents[1] / "parallel_worker.py"
FAMILY_WORKER = WORKER.parent / "parallel_family_worker.py"


def _env() -> dict:
    # one thread per process: the processes share this machine's cores (the results do not depend on it)
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(WORKER.parent)}


def _launch(
    processes: int, *args, timeout: int = 300, monitor: float | None = None, worker: Path = WORKER
) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(processes)]
    if monitor is not None:  # how often the launcher looks at its processes (it stops them all once one fails)
        command += ["--monitor-interval", str(monitor)]
    command += ["--master_addr", "127.0.0.1", "--master_port", str(free_port()), str(worker), *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=_env())


@pytest.fixture(scope="module")
def pipes():
    return load_pipes()


@pytest.mark.slow  # several processes
def test_one_generation_on_2_or_3_processes_is_bit_identical_to_one_process(tmp_path, pipes):
    done = _launch(3, "--out", tmp_path)
    assert done.returncode == 0, done.stderr[-4000:]
    results = [torch.load(tmp_path / f"rank{r}.pt") for r in range(3)]
    one = {key.split("/")[0]: run for key, run in results[2].items() if key.endswith("/one")}
    assert set(one) == set(CASES)
    for name in ("panorama-cdgs", "video-cdgs-overlap"):  # the worker's one-process runs are this process's
        assert torch.equal(one[name]["latents"], run_case(pipes, name)["latents"]), name
    checked = 0
    for processes, ranks in ((2, (0, 1)), (3, (0, 1, 2))):
        for name in CASES:
            ref = one[name]
            for mode in modes_for(name, processes):
                key = f"{name}/{processes}/{mode}"
                runs = [results[r][key] for r in ranks]
                for rank, run in zip(ranks, runs):
                    where = f"{key} on process {rank}"
                    assert torch.equal(run["latents"], ref["latents"]), where
                    if ref["scores"] is None:
                        assert run["scores"] is None, where
                    else:
                        assert torch.equal(run["scores"], ref["scores"]), where
                    assert run["evaluations"] == ref["evaluations"], where  # the group's total, as one process counts
                # the work was split: every process evaluated a part, and the parts add up to one process's work
                parts = [run["rows_here"] for run in runs]
                assert sum(parts) == ref["rows_here"] and max(parts) < sum(parts), (key, parts)
                if mode == "windows":  # even shares of every call, give or take a row per call
                    assert max(parts) <= 1.5 * sum(parts) / processes, (key, parts)
                checked += 1
    assert checked >= 2 * len(CASES)  # every case in some mode on both group sizes, most in both modes


@pytest.mark.slow  # several processes
def test_every_family_spread_over_two_processes_is_bit_identical_to_one_process(tmp_path):
    """SD, SDXL, FLUX, SD3, Z-Image, Qwen-Image, FLUX.2 [dev] and [klein], CogVideoX, Wan and LTX (tiny random
    components, made batch-invariant), the default method with two candidates, in both modes: every process returns
    the one-process latents, scores and counts."""
    from pipeline_kinds import KINDS

    done = _launch(2, "--out", tmp_path, worker=FAMILY_WORKER, timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    results = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for name in (name for name, kind in KINDS.items() if not kind.slow):
        ref = results[0][f"{name}/one"]
        assert torch.equal(results[1][f"{name}/one"]["latents"], ref["latents"]), name  # the same call everywhere
        assert ref["scores"] is not None and ref["evaluations"], name  # the search ran: candidates ranked
        for mode in ("candidates", "windows"):
            for rank in (0, 1):
                run, where = results[rank][f"{name}/{mode}"], f"{name} in {mode} mode on process {rank}"
                assert torch.equal(run["latents"], ref["latents"]), where
                assert torch.equal(run["scores"], ref["scores"]), where
                assert run["evaluations"] == ref["evaluations"], where
            parts = [results[rank][f"{name}/{mode}"]["rows_here"] for rank in (0, 1)]
            assert sum(parts) == ref["rows_here"] and max(parts) < sum(parts), (name, mode, parts)  # the work split


@pytest.mark.slow  # several processes
def test_a_process_failing_mid_run_stops_every_process_with_a_clear_error(tmp_path):
    # the launcher stops every process once one has failed; looking every 5 s, it lets the others meet the broken
    # group themselves first (else, on a loaded machine, some are stopped before they can say so). A hang would run
    # into the timeout.
    done = _launch(3, "--out", tmp_path, "--fail-at", 3, timeout=180, monitor=5)
    log = done.stdout + done.stderr
    assert done.returncode != 0
    # seeds that differ on one process are refused on every process before any model call
    for rank in range(3):
        assert f"process {rank} refused: `latents` differs between the processes of the group" in log
    assert "injected failure on process 1 at step 3" in log
    for rank in (0, 2):
        assert f"CDGS parallel search (candidates, process {rank} of 3): the process group broke while" in log


def test_a_search_group_needs_a_process_group_and_a_known_mode():
    with pytest.raises(ValueError, match="`parallel` must be one of"):
        SearchGroup("pipeline")
    if not torch.distributed.is_initialized():
        with pytest.raises(ValueError, match="needs an initialised torch.distributed process group"):
            SearchGroup("candidates")


def test_pipelines_refuse_a_bad_parallel_before_any_work(pipes):
    pipe = pipes["panorama"]
    with pytest.raises(ValueError, match="`parallel` must be None, one of"):
        pipe("a landscape", height=64, width=256, num_inference_steps=4, parallel="gpus")
    with pytest.raises(ValueError, match="needs an initialised torch.distributed"):
        pipe("a landscape", height=64, width=256, num_inference_steps=4, parallel="windows")


@pytest.fixture
def group_of_one():
    """A gloo process group of one process in this process (torch.distributed initialised, nothing to split)."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{free_port()}", rank=0, world_size=1)
    yield
    dist.destroy_process_group()


def test_a_group_of_one_gives_the_plain_result_and_refuses_what_it_cannot_split(pipes, group_of_one):
    for name in ("panorama-cdgs-overlap", "video-sequential"):
        for mode in ("candidates", "windows"):
            assert torch.equal(run_case(pipes, name, parallel=mode)["latents"], run_case(pipes, name)["latents"])
    with pytest.raises(ValueError, match="not offered with `method='syncdiffusion'`"):
        pipes["panorama"]("a landscape", height=64, width=256, method="syncdiffusion", parallel="candidates")


def test_guided_search_refuses_a_group_that_is_not_a_search_group():
    from diffusers import DDIMScheduler

    from cdgs_gen import CDGSConfig, ResamplingScheduler, WindowCompositor, guided_search, plan_windows

    scheduler = DDIMScheduler()
    scheduler.set_timesteps(4)
    with pytest.raises(ValueError, match="`group` must be a cdgs_gen.SearchGroup or None, got str"):
        guided_search(
            lambda w, t, r: w,
            torch.zeros(2, 1, 8),
            ResamplingScheduler(scheduler),
            WindowCompositor({2: plan_windows(8, 4, 2)}),
            CDGSConfig(method="multidiffusion", num_candidates=2, num_outputs=1),
            group="candidates",
        )


@pytest.mark.slow  # several processes
def test_cli_parallel_candidates_writes_what_one_process_writes(tmp_path):
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("a wide landscape at sunset\n")
    flags = ["--prompts", prompts, "--steps", "8", "--width", "256", "--device", "cpu", "--seeds", "3"]
    command = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2"]
    command += ["--main_process_port", str(free_port()), "-m", "cdgs_gen.apps.cli", "panorama"]
    command += [*map(str, flags), "--out", str(tmp_path / "group"), "--parallel", "candidates"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=_env())
    assert done.returncode == 0, done.stderr[-4000:]
    assert cli.main(["panorama", *map(str, flags), "--out", str(tmp_path / "one")]) == 0
    group, one = tmp_path / "group", tmp_path / "one"
    assert (group / "p0001-s3.png").read_bytes() == (one / "p0001-s3.png").read_bytes()
    row_group = json.loads((group / "manifest.jsonl").read_text())
    row_one = json.loads((one / "manifest.jsonl").read_text())
    assert row_group["key"] == row_one["key"]  # the same item: a job may resume on another number of GPUs
    assert row_group["nfe"] == row_one["nfe"] and row_group["scores"] == row_one["scores"]
    assert row_group["parallel"] == {"mode": "candidates", "processes": 2}
    assert len((group / "manifest.jsonl").read_text().splitlines()) == 1  # written once, by process 0
