"""The output folder as a store: atomic writes, the manifest appended under a lock, claims that let any number of
processes share one folder, and the clean-up of what a killed process left."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import socket
import tempfile
from pathlib import Path

from cdgs_gen.apps.manifest import MANIFEST, ManifestError, read_manifest

from .errors import CLIError
from .processes import crash_point

CLAIMS = ".claims"


def finished_rows(out: Path) -> dict[str, dict]:
    """Manifest rows by id whose file is there (a line without its file does not count; a torn line is skipped and
    its item redone)."""
    try:
        rows = read_manifest(out)
    except ManifestError as error:
        raise CLIError(str(error)) from None
    return {row["id"]: row for row in rows if "id" in row and (out / row["file"]).is_file()}


def finished_ids(out: Path) -> set[str]:
    return set(finished_rows(out))


def claim(out: Path, item_id: str) -> bool:
    """Claims ``item_id`` for this process (an exclusive claim file); False when a live process holds it. A claim
    left by a process that is gone (same host, no such pid) is taken over."""
    folder = out / CLAIMS
    folder.mkdir(exist_ok=True)
    path = folder / f"{item_id}.claim"
    me = json.dumps({"pid": os.getpid(), "host": socket.gethostname()})
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileNotFoundError:  # another process removed the (empty) claims folder as it finished
            folder.mkdir(exist_ok=True)
            continue
        except FileExistsError:
            if _claim_is_stale(path):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                continue
            return False
        except OSError as error:
            raise CLIError(f"cannot claim {item_id} in {out}: {error.strerror or error}.") from None
        try:
            _write_claim(fd, me)
        except OSError as error:  # e.g. the disk filled up between the claim's creation and its write
            with contextlib.suppress(OSError):
                path.unlink()
            raise CLIError(f"cannot claim {item_id} in {out}: {error.strerror or error}.") from None
        return True
    return False


def _write_claim(fd: int, text: str) -> None:
    with os.fdopen(fd, "w") as f:
        f.write(text)


def remove_empty_claims(out: Path) -> None:
    """The claims folder goes once no claim is left in it (another process may still be adding one: then it stays)."""
    with contextlib.suppress(OSError):
        (out / CLAIMS).rmdir()


def _claim_is_stale(path: Path) -> bool:
    """Whether a claim's process is gone (this host, no such pid), or the claim was torn by a kill -9 between its
    creation and its write (then nobody can be working on it)."""
    try:
        owner = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        owner = {}
    return owner.get("host", socket.gethostname()) == socket.gethostname() and not _alive(owner.get("pid"))


def _alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def drop_own(out: Path) -> None:
    """Removes this process's claims and partial files (an interrupted run: a signal may land between a claim and the
    ``finally`` that releases it), then the claims folder if it is empty."""
    me = {"pid": os.getpid(), "host": socket.gethostname()}
    for path in (out / CLAIMS).glob("*.claim") if (out / CLAIMS).is_dir() else []:
        with contextlib.suppress(OSError, json.JSONDecodeError):
            if json.loads(path.read_text() or "{}") == me:
                path.unlink()
    for partial in out.glob(f".*.{_owner()}.*.partial.*") if out.is_dir() else []:
        with contextlib.suppress(OSError):
            partial.unlink()
    remove_empty_claims(out)


def clean_stale_claims(out: Path) -> None:
    """Removes claims whose process is gone (a kill -9 between claiming and releasing)."""
    for path in (out / CLAIMS).glob("*.claim") if (out / CLAIMS).is_dir() else []:
        if _claim_is_stale(path):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()


def release(out: Path, item_id: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        (out / CLAIMS / f"{item_id}.claim").unlink()


@contextlib.contextmanager
def atomic_path(final: Path):
    """Yields a temporary path beside ``final`` (same suffix); renames it to ``final`` only if the block succeeds."""
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.{_owner()}.", suffix=f".partial{final.suffix}", dir=final.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def append_manifest(out: Path, row: dict) -> None:
    """Appends one line under an exclusive lock (processes share the file), flushed to disk."""
    with open(out / MANIFEST, "a+", encoding="utf-8") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            f.seek(0, os.SEEK_END)
            if f.tell() > 0:  # a crash mid-append leaves a torn last line: start a fresh one after it
                f.seek(f.tell() - 1)
                if f.read(1) != "\n":
                    f.write("\n")
            f.write(json.dumps(row, allow_nan=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _owner() -> str:
    """This process in a temporary file's name (host hash and pid), so a cleaner can tell a live writer's file from a
    killed one's."""
    host = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
    return f"o{host}-{os.getpid()}"


_OWNER = re.compile(r"\.o([0-9a-f]{8})-(\d+)\.")


def clean_partials(out: Path) -> None:
    """Removes what a killed process leaves: partial outputs and writability probes (both named ``.*.partial.*``).
    A file whose writer is alive (another process on the same folder) is left alone."""
    here = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
    for partial in out.glob(".*.partial.*"):
        owner = _OWNER.search(partial.name)
        if owner and (owner.group(1) != here or _alive(int(owner.group(2)))):
            continue
        with contextlib.suppress(OSError):
            partial.unlink()


def check_out(out: Path) -> None:
    """The output folder can be made and written, checked without creating anything (nothing is left behind when a
    later check refuses the command)."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"output folder {str(out)!r} exists and is not a folder.")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CLIError(f"output folder {str(out)!r} is not writable: {str(probe)!r} is not a folder.")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise CLIError(f"output folder {str(out)!r} is not writable ({str(probe)!r} is read-only).")


def make_out(out: Path) -> None:
    """Creates the output folder and proves it writable with a probe named like a partial (a kill -9 mid-probe
    leaves a file the next run cleans)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=f".write-test.{_owner()}.", suffix=".partial.probe"):
            crash_point("probe")
    except OSError as error:
        raise CLIError(f"output folder {str(out)!r} is not writable: {error.strerror or error}.") from None
