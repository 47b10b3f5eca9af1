"""The manifest: one JSON line per finished output, next to the frames.

A line is added only after its file is in place (written to a temporary file and renamed), as
one ``write`` on a file opened for appending, then flushed to disk; so the manifest never lists
a file that is not finished, and a finished, recorded file is never lost. At the start of a run
the manifest is compacted (the last record of each path, torn or foreign lines dropped) and
rewritten atomically (temporary file + rename).

Line fields: ``kind`` ("frame", "movie" or "contact_sheet"), ``render``, ``frame``, ``path``
(relative to the manifest's folder), ``bytes``, ``sha256``, ``settings`` (hash of every setting
the file depends on), ``device``, ``worker`` (host:pid that rendered it), ``timings`` (ms),
``written`` (UTC, ISO 8601).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from pathlib import Path

from ..errors import InputError
from ..io import atomic_write_text

__all__ = ["Manifest", "file_sha256", "settings_hash", "remove_stale_temporaries"]


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def settings_hash(settings: dict) -> str:
    """SHA-256 of a canonical JSON of ``settings`` (sorted keys, repr of floats)."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove temporary files a killed writer left for ``path`` (the atomic writers' names:
    ``.NAME.tmp-*`` beside it); return what was removed."""
    removed = []
    parent = path.parent
    if not parent.is_dir():
        return removed
    for tmp in parent.glob(f".{path.name}.tmp-*"):
        with contextlib.suppress(OSError):
            tmp.unlink()
            removed.append(tmp)
    return removed


class Manifest:
    """The records of one render's finished files.

    Parameters
    ----------
    path : Path
        The ``.jsonl`` file; created (with its folder) on the first record.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.records: dict[str, dict] = {}
        self.dropped = 0
        self._lines = 0
        if self.path.exists():
            try:
                text = self.path.read_text(encoding="utf-8", errors="replace")
            except OSError as exc:
                raise InputError(f"{self.path}: cannot read the manifest "
                                 f"({exc.strerror or exc})") from None
            for line in text.splitlines():
                try:
                    record = json.loads(line)
                    key = record["path"]
                except (ValueError, KeyError, TypeError):
                    self.dropped += int(bool(line.strip()))
                    continue
                self.records[key] = record
                self._lines += 1
        self._fd = None

    def relative(self, file: Path) -> str:
        return os.path.relpath(file, self.path.parent)

    def is_current(self, file: Path, settings: str) -> bool:
        """True when ``file`` exists and matches its record's checksum and settings hash."""
        record = self.records.get(self.relative(file))
        if record is None or record.get("settings") != settings or not file.is_file():
            return False
        try:
            if file.stat().st_size != record.get("bytes"):
                return False
            return file_sha256(file) == record.get("sha256")
        except OSError:
            return False

    def compact(self) -> None:
        """Rewrite the manifest atomically: one line per path whose file still exists."""
        remove_stale_temporaries(self.path)
        keep = {k: r for k, r in self.records.items() if (self.path.parent / k).is_file()}
        if len(keep) == self._lines and not self.dropped:
            return
        self.records = keep
        self.dropped = 0
        self._lines = len(keep)
        if self.path.parent.is_dir():
            atomic_write_text(self.path, "".join(json.dumps(r, sort_keys=True) + "\n"
                                                 for r in keep.values()))

    def add(self, file: Path, **fields) -> dict:
        """Record a finished ``file`` (already in place): size, SHA-256 and ``fields``."""
        record = {"path": self.relative(file), "bytes": file.stat().st_size,
                  "sha256": fields.pop("sha256", None) or file_sha256(file),
                  "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **fields}
        line = (json.dumps(record, sort_keys=True) + "\n").encode()
        try:
            if self._fd is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            written = os.write(self._fd, line)
            if written != len(line):
                raise OSError(28, "short write (disk full?)")
            os.fsync(self._fd)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot add to the manifest ({exc.strerror or exc}); "
                             f"{file} is written but not recorded, and will be rendered again "
                             "on the next run") from None
        self.records[record["path"]] = record
        return record

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None
