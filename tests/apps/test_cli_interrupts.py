"""Ctrl-C and SIGTERM during ``cdgs-gen``: one line (what was interrupted, how many items are done, how to go on),
exit code 130 / 143, claims released, no partial file, and a rerun of the same command finishing the job. The Python
API keeps diffusers' interrupt behaviour (no handler of ours outside the command)."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import accelerate_cli

from cdgs_gen.apps import cli

FAST = ["--method", "multidiffusion", "--steps", "2", "--device", "cpu"]
LINE = re.compile(
    r"^cdgs-gen: interrupted by (Ctrl-C \(SIGINT\)|SIGTERM) (during (p\d{4}-s\d+)|while [a-z ]+); "
    r"(?:(\d+) of (\d+) items done in (.+); rerun the same command to resume|no item was started; rerun the same "
    r"command to start)\.$"
)


@pytest.fixture(autouse=True)
def _sigint_as_at_a_terminal():
    """A shell's background job without job control starts with SIGINT ignored, and the command keeps an ignored
    SIGINT ignored (as nohup'd jobs expect: ``test_an_ignored_sigint_stays_ignored``). These tests are about Ctrl-C at
    a terminal, so they start from Python's own handler here and from the default disposition in a child."""
    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _child_sigint_default() -> None:  # preexec_fn of the commands started here
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _prompts(tmp_path: Path) -> Path:
    path = tmp_path / "p.txt"
    path.write_text("a wide landscape panorama\na panorama at sunset\n")
    return path


def _args(prompts: Path, out: Path) -> list[str]:
    return ["panorama", "--prompts", str(prompts), "--out", str(out), "--seeds", "0-1", *FAST]


def _leftovers(out: Path) -> list[str]:
    """Anything but finished outputs and the manifest: claims (and their folder), partial files, probes."""
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def _last_line(err: str) -> str:
    return [line for line in err.splitlines() if line.strip()][-1]


@pytest.mark.parametrize(
    ("point", "name", "code", "done"),
    [
        ("claimed", "INT", 130, 0),  # the first item claimed, nothing written yet
        ("partial-written", "TERM", 143, 0),  # its picture half-way into a temporary file
        ("appended", "TERM", 143, 1),  # its manifest line written, its claim not yet released
    ],
)
def test_a_signal_stops_the_run_in_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch, point, name, code, done):
    prompts, out = _prompts(tmp_path), tmp_path / "out"
    monkeypatch.setenv("CDGS_GEN_KILL_AT", point)
    monkeypatch.setenv("CDGS_GEN_KILL_SIGNAL", name)
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    assert cli.main(_args(prompts, out)) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    match = LINE.match(_last_line(err))
    assert match, _last_line(err)
    assert match.group(3) == "p0001-s0"  # the item in flight is named
    assert (int(match.group(4)), int(match.group(5)), match.group(6)) == (done, 4, str(out))
    assert _leftovers(out) == []  # no claim, no claims folder, no partial picture
    assert len(list(out.glob("*.png"))) == done
    # the handlers were the command's only: the caller's (pytest's) are back
    assert {sig: signal.getsignal(sig) for sig in before} == before
    monkeypatch.delenv("CDGS_GEN_KILL_AT")
    assert cli.main(_args(prompts, out)) == 0  # the same command resumes and finishes
    resumed = f"resuming: {done} of 4 items already done" in capsys.readouterr().out
    assert resumed == (done > 0)
    assert len(list(out.glob("*.png"))) == 4 and _leftovers(out) == []


def test_an_ignored_sigint_stays_ignored(tmp_path, capsys, monkeypatch):
    """Started with SIGINT ignored (nohup, a background job), the command does not take it over: a SIGINT at the
    first claim changes nothing and the run finishes."""
    prompts, out = _prompts(tmp_path), tmp_path / "out"
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    monkeypatch.setenv("CDGS_GEN_KILL_AT", "claimed")
    monkeypatch.setenv("CDGS_GEN_KILL_SIGNAL", "INT")
    assert cli.main(_args(prompts, out)) == 0
    assert "interrupted" not in capsys.readouterr().err
    assert len(list(out.glob("*.png"))) == 4 and _leftovers(out) == []
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


@pytest.mark.slow  # a process of its own
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_while_the_command_starts_is_one_line_too(tmp_path, sig, code):
    """Sent by another process 1.5 s after the start (the libraries are still loading): no traceback, the exit code
    a shell expects, and nothing made."""
    out = tmp_path / "out"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "cdgs_gen.apps.cli", *_args(_prompts(tmp_path), out)],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_child_sigint_default,
    )
    time.sleep(1.5)
    process.send_signal(sig)
    err = process.communicate(timeout=120)[1]
    assert process.returncode == code, err[-800:]
    assert "Traceback" not in err
    assert LINE.match(_last_line(err)), _last_line(err)
    assert not out.exists() or _leftovers(out) == []


@pytest.mark.slow  # several processes
def test_sigterm_under_accelerate_launch_releases_every_claim(tmp_path):
    """Process 0 of two gets SIGTERM while it holds a claim; the launcher then stops process 1. No claim or partial
    file is left, and the same command, rerun, makes every item."""
    prompts, out = _prompts(tmp_path), tmp_path / "out"
    launch = accelerate_cli(*_args(prompts, out))
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    stopped = subprocess.run(
        launch,
        env={**env, "CDGS_GEN_KILL_AT": "partial-written", "CDGS_GEN_KILL_SIGNAL": "TERM", "CDGS_GEN_KILL_RANK": "0"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert stopped.returncode != 0
    assert "Traceback" not in "\n".join(line for line in stopped.stderr.splitlines() if "cdgs_gen" in line)
    assert any(LINE.match(line) for line in stopped.stderr.splitlines()), stopped.stderr[-1500:]
    assert _leftovers(out) == []
    finished = subprocess.run(launch, env=env, capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr[-1500:]
    assert len(list(out.glob("*.png"))) == 4 and _leftovers(out) == []
