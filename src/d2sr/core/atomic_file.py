"""Files replaced atomically: written beside their place under a temporary name, then renamed over
it, so a reader (a report, a resumed run, `d2sr evaluate`) finds the old file or the new one, never
half of one. Every file the project rewrites in place goes through here (checkpoint.pt, config.yaml,
branch.json, evaluation.json, policy.pt, weights_version, evaluation videos).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_path(path: Path, pid: int | str | None = None) -> Path:
    """Where process `pid` (default: this one; "*" for a glob of any process's) writes `path`
    before renaming it: hidden, and ending in `path`'s suffix, by which ffmpeg picks its format."""
    path = Path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid() if pid is None else pid}{path.suffix}")


@contextmanager
def replacing(path: Path, *, fsync: bool = False) -> Iterator[Path]:
    """Yield the temporary path to write `path`'s new content to; on leaving, rename it over `path`
    (after flushing it to disk with fsync=True, for files a crash must not lose); on an error,
    delete it and re-raise, so nothing half-written is left behind."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    """Replace the text file `path` atomically."""
    with replacing(path) as tmp:
        tmp.write_text(text)


def remove_leftovers(path: Path) -> list[Path]:
    """Delete the temporary files of writes of `path` that other processes began and never renamed
    (killed mid-write: a session's end, kill -9); this process's own write in progress is kept.
    Only for a file's one writer, once it knows it is that one. Returns the files deleted."""
    path = Path(path)
    own = temporary_path(path)
    stale = sorted(p for p in path.parent.glob(temporary_path(path, "*").name) if p != own)
    for leftover in stale:
        leftover.unlink(missing_ok=True)
    return stale
