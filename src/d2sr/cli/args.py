"""Argument helpers shared by the `d2sr` commands."""

from __future__ import annotations

import sys


def positional(argv: list[str] | None, flag: str) -> list[str]:
    """argv with its leading positional arguments moved behind `flag`: `d2sr plot a b --out x`
    reads as `--run-dirs a b --out x` for the config parser."""
    argv = list(sys.argv[1:] if argv is None else argv)
    flags_at = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    return [flag, *argv[:flags_at], *argv[flags_at:]] if flags_at else argv
