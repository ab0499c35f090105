"""Files replaced atomically: written beside their place under a temporary name, then renamed over
it, so a reader (a report, a resumed run, `d2sr evaluate`) finds the old file or the new one, never
half of one. Every file the project rewrites in place goes through here: checkpoint.pt,
weights_version, config.yaml, metrics.csv (a header upgrade), branch.json, evaluation.json,
policy.pt, evaluation videos, figures, report.md, ONNX and TorchScript exports, Foxglove views.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_path(path: Path, pid: int | None = None) -> Path:
    """Where process `pid` (default: this one) writes `path` before renaming it: hidden, and
    ending in `path`'s suffix, by which writers such as ffmpeg pick their format."""
    path = Path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid() if pid is None else pid}{path.suffix}")


@contextmanager
def replacing(path: Path, *, fsync: bool = False) -> Iterator[Path]:
    """Yield the temporary path to write `path`'s new content to; on leaving, rename it over `path`;
    on an error, delete it and re-raise, so nothing half-written is left behind. With fsync=True
    (files a crash must not lose) the content is on disk before the rename and the rename after it."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        yield tmp
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync:
        _fsync(path.parent)  # the directory entry: the rename itself


def write_text(path: Path, text: str) -> None:
    """Replace the UTF-8 text file `path` atomically."""
    with replacing(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def remove_leftovers(path: Path) -> list[Path]:
    """Delete the temporary files of writes of `path` that other processes began and never renamed
    (killed mid-write: a session's end, kill -9); this process's own write in progress is kept.
    Only for a file's one writer, once it knows it is that one. Returns the files deleted."""
    path = Path(path)
    own = temporary_path(path)
    pattern = f".{glob.escape(path.stem)}.tmp-*{glob.escape(path.suffix)}"
    stale = sorted(p for p in path.parent.glob(pattern) if p != own)
    for leftover in stale:
        leftover.unlink(missing_ok=True)
    return stale


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
