"""How run directories name what they are: `<label>-s<seed>`, the variant label and the seed,
and the paper's names for the labels that are methods. Figures group by these, reports and
experiments select by them."""

from __future__ import annotations

import re
from pathlib import Path

from d2sr.core.methods import METHODS

_RUN_NAME = re.compile(r"^(?P<label>.+)-s(?P<seed>\d+)$")


def run_label(run_dir: Path) -> str:
    """The variant label of a run directory named `<label>-s<seed>` (the whole name otherwise)."""
    match = _RUN_NAME.match(Path(run_dir).name)
    return match["label"] if match else Path(run_dir).name


def run_seed(run_dir: Path) -> int | None:
    """The seed of a run directory named `<label>-s<seed>` (None otherwise)."""
    match = _RUN_NAME.match(Path(run_dir).name)
    return int(match["seed"]) if match else None


def display_name(label: str) -> str:
    """The paper's name for a label that is a method name (`d2sr` -> `D2SR`), and for the method
    a variant label starts with (`d2sr-warmup` -> `D2SR-warmup`); any other label as it is."""
    if label in METHODS:
        return METHODS[label].paper_name
    head, dash, rest = label.partition("-")
    return f"{METHODS[head].paper_name}-{rest}" if dash and head in METHODS else label


def group_order(name: str) -> tuple[int, str]:
    """Sort key of a group: the paper's methods in the method table's order, then the rest by name."""
    order = [m.paper_name for m in METHODS.values()]
    return (order.index(name), "") if name in order else (len(order), name)
