"""The process group as the CLI sees it: this process's rank, the CLI's own collectives (a lost peer is one line)
and the kill-point test hook."""

from __future__ import annotations

import os
import signal


def crash_point(name: str) -> None:
    """Test hook: ``CDGS_GEN_KILL_AT=<name>`` makes the process SIGKILL itself here (the kill -9 tests); with
    ``CDGS_GEN_KILL_RANK=<r>`` only process ``r`` of a group does; ``CDGS_GEN_KILL_SIGNAL=INT|TERM`` sends that signal
    instead (the interrupt tests: Ctrl-C, a scheduler's SIGTERM)."""
    if os.environ.get("CDGS_GEN_KILL_AT") != name:
        return
    rank = os.environ.get("CDGS_GEN_KILL_RANK")
    if rank is None or int(rank) == process_rank():
        os.kill(os.getpid(), getattr(signal, "SIG" + os.environ.get("CDGS_GEN_KILL_SIGNAL", "KILL")))


def collective(what: str, run):
    """One collective of the CLI; a lost peer becomes the one-line "process group broke" error."""
    from cdgs_gen.parallel import ProcessGroupBroke

    try:
        return run()
    except ProcessGroupBroke:
        raise
    except Exception as error:  # gloo / NCCL: RuntimeError, DistBackendError, DistNetworkError
        raise ProcessGroupBroke(
            f"process {process_rank()} of {world_size()}: the process group broke while {what}; another process "
            f"failed or exited: its own error is reported above by the launcher. ({type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''})"
        ) from None


def process_rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def world_size() -> int:
    import torch.distributed as dist

    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
