"""Ctrl-C and SIGTERM in ``cdgs-gen``: the run stops at once with one line and the exit code a shell expects.

SIGINT (Ctrl-C) and SIGTERM (what a cluster scheduler, ``kill`` or a launcher sends before it kills a job) both
raise :class:`Interrupted` in the main thread, so every ``finally`` on the way out runs: the item in flight loses its
temporary file (``store.atomic_path``), its claim is released, the process group is left. A manifest line being
appended is finished first (:func:`deferred`), so the manifest never ends in a torn line because of a signal.
Only the command line installs these handlers; the Python API and the page keep diffusers' own interrupt behaviour
(``pipe._interrupt`` from a step-end callback)."""

from __future__ import annotations

import contextlib
import signal
from dataclasses import dataclass, field

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + the signal's number, as a shell reports it
NAMES = {signal.SIGINT: "Ctrl-C (SIGINT)", signal.SIGTERM: "SIGTERM"}


class Interrupted(BaseException):
    """A signal stopped the run (a BaseException, like KeyboardInterrupt: no ``except Exception`` swallows it)."""

    def __init__(self, signum: int):
        super().__init__(NAMES.get(signum, f"signal {signum}"))
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.signum, 128 + int(self.signum))


@dataclass
class Progress:
    """What the run is doing, for the interrupt's one line."""

    stage: str = "starting"  # "loading the model", "generating", ...
    out: object = None  # the output folder (a Path) once known
    item_ids: set = field(default_factory=set)
    current: str | None = None

    def reset(self) -> None:
        self.__init__()


PROGRESS = Progress()
_state = {"deferring": 0, "pending": None}


def _handler(signum, frame):
    if _state["deferring"]:
        _state["pending"] = signum  # raised when the critical section ends
        return
    # one signal stops the run; more of them (a launcher forwarding SIGTERM after the terminal's SIGINT, a second
    # Ctrl-C) must not interrupt the clean-up on the way out
    for sig in EXIT_CODES:
        signal.signal(sig, signal.SIG_IGN)
    raise Interrupted(signum)


def install() -> dict:
    """Installs the handlers (main thread only); returns the previous ones for :func:`restore`."""
    previous = {}
    for sig in EXIT_CODES:
        if signal.getsignal(sig) is signal.SIG_IGN:  # nohup, a shell's background job: the signal stays ignored
            continue
        with contextlib.suppress(ValueError):  # not the main thread: leave Python's defaults
            previous[sig] = signal.signal(sig, _handler)
    _state.update(deferring=0, pending=None)
    return previous


def restore(previous: dict) -> None:
    for sig, handler in previous.items():
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(sig, handler)


@contextlib.contextmanager
def deferred():
    """A signal that arrives inside the block is acted on when the block ends (a manifest line is written whole)."""
    _state["deferring"] += 1
    try:
        yield
    finally:
        _state["deferring"] -= 1
        pending = _state["pending"]
        if pending is not None and not _state["deferring"]:
            _state["pending"] = None
            _handler(pending, None)


def message(error: Interrupted) -> str:
    """The one line: what was interrupted, how many items are done, how to go on."""
    from .store import finished_ids

    what = NAMES.get(error.signum, str(error))
    p = PROGRESS
    if p.out is None or not p.item_ids:
        return (
            f"cdgs-gen: interrupted by {what} while {p.stage}; no item was started; rerun the same command to start."
        )
    try:
        done = len(finished_ids(p.out) & p.item_ids) if p.out.is_dir() else 0
    except Exception:  # a manifest that cannot be read is reported by the rerun, not here
        done = 0
    during = f" during {p.current}" if p.current else f" while {p.stage}"
    return (
        f"cdgs-gen: interrupted by {what}{during}; {done} of {len(p.item_ids)} items done in {p.out}; rerun the same "
        "command to resume."
    )
