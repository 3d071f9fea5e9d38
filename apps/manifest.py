"""The one reader of ``manifest.jsonl``, shared by ``cdgs-gen`` (what is done) and ``cdgs-eval`` (what to score).

A manifest is one JSON object a line, appended under a lock. A crash mid-append leaves a torn fragment (not valid
JSON; the next append starts a fresh line after it): fragments are skipped. A line that is valid JSON but not an
object with a string ``file`` (and, when present, a string ``id``) is not something a crash makes: it is refused,
naming the file and line. An item listed twice (by ``id``, else by ``file``) counts once: the last line wins.
"""

from __future__ import annotations

import json
from pathlib import Path

MANIFEST = "manifest.jsonl"


class ManifestError(ValueError):
    """A manifest line that no crash could have written (valid JSON of the wrong shape)."""


def read_manifest(folder: Path, with_lines: bool = False) -> list:
    """The rows of ``folder/manifest.jsonl``, one per item in first-seen order (the last line for an item wins);
    ``[]`` without a manifest. Torn fragments are skipped. ``with_lines=True`` gives ``(line number, row)`` pairs."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return []
    rows: dict[str, tuple[int, dict]] = {}
    text = path.read_bytes().decode("utf-8", errors="replace")
    for n, raw in enumerate(text.splitlines(), 1):
        if not raw.strip():
            continue
        try:
            row = json.loads(raw)
        except (json.JSONDecodeError, RecursionError):  # a torn line from a crash mid-append
            continue
        if not isinstance(row, dict) or not isinstance(row.get("file"), str) or not isinstance(row.get("id", ""), str):
            raise ManifestError(
                f"{path}:{n}: not a manifest line (a JSON object with a string 'file'); got {raw[:80]!r}."
            )
        rows[row.get("id") or row["file"]] = (n, row)
    return list(rows.values()) if with_lines else [row for _, row in rows.values()]
