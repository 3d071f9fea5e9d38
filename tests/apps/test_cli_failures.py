"""Failures of ``cdgs-gen`` end in one line and leave nothing behind: a lost peer in a process group (killed the
moment the other writes an item's manifest line), an item too large for memory, a full disk at the claim, and the
claims folder of a finished run."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import free_port

from cdgs_gen.apps import cli

FAST = ["--method", "multidiffusion", "--steps", "2", "--device", "cpu"]


def _prompts(tmp_path: Path, text: str = "a wide landscape panorama\n") -> Path:
    path = tmp_path / "prompts.txt"
    path.write_text(text)
    return path


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.startswith("cdgs-gen: error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    return lines[0]


def test_an_item_too_large_for_memory_is_refused_before_any_work_with_the_figure(tmp_path, capsys):
    out = tmp_path / "out"
    code = cli.main(
        ["panorama", "--prompts", str(_prompts(tmp_path)), "--out", str(out), *FAST, "--width", "1073741824"]
    )
    assert code == 2
    line = _one_line(capsys.readouterr().err)
    assert "item p0001-s0: a 1073741824 x 64 px panorama does not fit" in line
    assert "GiB" in line and "--width" in line
    assert not out.exists()  # nothing made


def test_the_memory_estimate_counts_latents_and_the_decoded_output_and_lets_a_million_px_panorama_through():
    from cdgs_gen.synthetic import load_demo_panorama

    pipe = load_demo_panorama()
    kw = {"width": 1_000_000, "height": 64, "num_candidates": 4}
    need = cli.memory_needed(pipe, "panorama", kw)
    channels = pipe.unet.config.in_channels
    assert need["latents"] == channels * 8 * 125_000 * 4 * cli.SEARCH_COPIES
    assert need["decoded"] == 3 * 64 * 1_000_000 * cli.DECODE_BYTES
    item = cli.Item(id="p0001-s0", prompt="a", seed=0, args={})
    cli.check_memory(pipe, "panorama", item, kw, "cpu")  # fits (about 0.3 + 1.1 GiB): no error
    with pytest.raises(cli.CLIError, match="does not fit"):
        cli.check_memory(pipe, "panorama", item, {**kw, "width": 10**10}, "cpu")


def test_a_full_disk_at_the_claim_is_one_line_and_leaves_no_claim(tmp_path, capsys, monkeypatch):
    def full(fd, text):
        os.close(fd)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(cli.store, "_write_claim", full)  # the store writes the claims
    out = tmp_path / "out"
    assert cli.main(["panorama", "--prompts", str(_prompts(tmp_path)), "--out", str(out), *FAST]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"cannot claim p0001-s0 in {out}: {os.strerror(errno.ENOSPC)}." in line
    assert not (out / cli.CLAIMS).exists()  # the torn claim removed, then its empty folder


def test_a_finished_run_leaves_no_claims_folder(tmp_path):
    out = tmp_path / "out"
    assert cli.main(["panorama", "--prompts", str(_prompts(tmp_path)), "--out", str(out), *FAST]) == 0
    assert (out / "p0001-s0.png").is_file()
    assert not (out / cli.CLAIMS).exists()


@pytest.mark.slow  # several processes
def test_a_peer_killed_at_the_manifest_moment_ends_the_survivor_in_one_line_with_its_claim_released(tmp_path):
    """``--parallel candidates`` on two gloo processes: process 1 is killed (SIGKILL) right after the first item is
    generated, while process 0 writes its manifest line. Process 0 writes it, then meets the broken group at the next
    item's agreement and exits with one line, its claim released and no claims folder left."""
    prompts = _prompts(tmp_path)
    out, logs = tmp_path / "out", tmp_path / "logs"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--monitor-interval", "5"]
    command += ["--master_addr", "127.0.0.1", "--master_port", str(free_port())]
    command += ["--log-dir", str(logs), "--redirects", "3", "-m", "cdgs_gen.apps.cli", "panorama"]
    command += ["--prompts", str(prompts), "--out", str(out), *FAST, "--num-candidates", "2", "--seeds", "0-1"]
    command += ["--parallel", "candidates"]
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "CDGS_GEN_KILL_AT": "item-generated",
        "CDGS_GEN_KILL_RANK": "1",
    }
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode != 0
    survivor = next(logs.rglob("0/stderr.log")).read_text()
    line = _one_line(survivor)
    assert "process 0 of 2: the process group broke while agreeing on item p0001-s1" in line
    rows = [json.loads(r) for r in (out / "manifest.jsonl").read_text().splitlines()]
    assert [r["id"] for r in rows] == ["p0001-s0"]  # the item generated before the kill is written, once
    assert (out / rows[0]["file"]).is_file()
    assert not (out / cli.CLAIMS).exists()
