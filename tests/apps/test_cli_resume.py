"""Repeated, killed and concurrent runs of ``cdgs-gen`` on one output folder: every item computed once, resumed runs
byte-identical to an uninterrupted one, nothing left behind, a rerun with other arguments refused."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cdgs_gen.apps import cli

FAST = ["--method", "multidiffusion", "--steps", "2", "--device", "cpu"]
PROMPTS = "a wide landscape panorama\na panorama at sunset\n"


def _env(**extra):
    return {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", **extra}


def _cmd(prompts: Path, out: Path, *extra) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cdgs_gen.apps.cli",
        "panorama",
        "--prompts",
        str(prompts),
        "--out",
        str(out),
        *FAST,
        *extra,
    ]


def _rows(out: Path) -> list[dict]:
    rows = []
    for raw in (out / "manifest.jsonl").read_text().splitlines():
        try:
            rows.append(json.loads(raw))
        except json.JSONDecodeError:
            continue  # the torn line of a killed append
    return rows


def _outputs(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.png"))}


def _leftovers(out: Path) -> list[str]:
    hidden = [p.name for p in out.glob(".*") if p.name != ".claims"]
    claims = [p.name for p in (out / ".claims").glob("*")] if (out / ".claims").is_dir() else []
    return hidden + claims


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run: the bytes every resumed run must reproduce."""
    root = tmp_path_factory.mktemp("reference")
    prompts = root / "p.txt"
    prompts.write_text(PROMPTS)
    out = root / "out"
    assert cli.main(_cmd(prompts, out, "--seeds", "0-1")[3:]) == 0  # in this process: the same bytes, no start-up
    return prompts, _outputs(out), {(r["id"], r["key"], r["file"]) for r in _rows(out)}


@pytest.mark.slow  # several processes
@pytest.mark.parametrize("point", ["probe", "claimed", "partial-written", "renamed", "appended"])
def test_kill_9_then_resume_is_byte_identical(tmp_path, reference, point, capsys):
    prompts, expected_files, expected_rows = reference
    out = tmp_path / "out"
    killed = subprocess.run(
        _cmd(prompts, out, "--seeds", "0-1"), env=_env(CDGS_GEN_KILL_AT=point), capture_output=True, timeout=300
    )
    assert killed.returncode == -9, killed.stderr[-500:]
    assert cli.main(_cmd(prompts, out, "--seeds", "0-1")[3:]) == 0  # the rerun, in this process
    assert _outputs(out) == expected_files
    rows = _rows(out)
    assert {(r["id"], r["key"], r["file"]) for r in rows} == expected_rows
    assert len(rows) == len(expected_rows)  # every item once in the manifest
    assert _leftovers(out) == []  # no partial, probe or claim survives the resume
    assert "4 of 4 items" in capsys.readouterr().out


@pytest.mark.slow  # several processes
@pytest.mark.parametrize("processes", [3])  # two processes: test_cli's accelerate run shares one folder too
def test_concurrent_processes_compute_each_item_once(tmp_path, reference, processes):
    prompts, expected_files, expected_rows = reference
    out = tmp_path / "out"
    running = [
        subprocess.Popen(
            _cmd(prompts, out, "--seeds", "0-1"), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        for _ in range(processes)
    ]
    for proc in running:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-500:]
    rows = _rows(out)
    assert sorted(r["id"] for r in rows) == sorted(i for i, _, _ in expected_rows)  # once each: no duplicate line
    assert _outputs(out) == expected_files
    assert _leftovers(out) == []


def test_a_rerun_with_other_arguments_is_refused_and_generates_nothing(tmp_path, capsys):
    prompts = tmp_path / "p.txt"
    prompts.write_text("a wide landscape panorama\n")
    out = tmp_path / "out"
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), *FAST]) == 0
    before = (out / "manifest.jsonl").read_text()
    capsys.readouterr()
    code = cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), *FAST[:-2], "--method", "sequential"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "already holds p0001-s0 made with other generation arguments" in err
    assert "method 'multidiffusion' there, 'sequential' now" in err
    assert (out / "manifest.jsonl").read_text() == before
    # the same command again resumes: nothing to do, nothing refused
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), *FAST]) == 0
    assert "1 of 1 items" in capsys.readouterr().out
    assert (out / "manifest.jsonl").read_text() == before


def test_a_stale_claim_is_taken_over_and_a_live_one_is_respected(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".claims").mkdir()
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket

    host = socket.gethostname()
    (out / ".claims" / "p0001-s0.claim").write_text(json.dumps({"pid": int(gone.stdout), "host": host}))
    assert cli.claim(out, "p0001-s0")  # its process is gone
    (out / ".claims" / "p0002-s0.claim").write_text(json.dumps({"pid": os.getppid(), "host": host}))
    assert not cli.claim(out, "p0002-s0")  # a live process holds it
    (out / ".claims" / "p0003-s0.claim").write_text("")  # torn by a kill between create and write
    assert cli.claim(out, "p0003-s0")


def test_candidate_seeds_never_collide():
    seeds = {cli.candidate_seed(s, k) for s in range(3) for k in range(1500)}
    assert len(seeds) == 3 * 1500
    assert cli.candidate_seed(1, 0) != cli.candidate_seed(0, 1000)  # seed * 1000 + k collided here
