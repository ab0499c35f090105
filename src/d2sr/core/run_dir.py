"""A run directory's files, read and written here and nowhere else (docs/design.md §8).

    <run>/config.yaml      the resolved settings of `d2sr train` and each service, and
                           `provenance`: one record per start (d2sr.core.provenance)
    <run>/metrics.csv      the learner's epochs (services/learner/reporting.py writes it)
    <run>/branch.json      what a branch started from (the learner writes it)
    <run>/evaluation.json  `d2sr evaluate`'s result
    <run>/checkpoint.pt    the learner's checkpoint (large, not shipped)
    <run>/episodes*.mcap   the replay's episode logs, one per start (large, not shipped)
    <run>/policy.pt        the shipped policy (d2sr.core.shipped_policy reads and writes it)

A config.yaml from an earlier version is read through `config.migrate`, so old runs resume.
A branch's metrics are read joined to its prefix's (`read_run_curve`), so every figure and
table sees its whole curve from epoch 1.
"""

from __future__ import annotations

import csv
import fcntl
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from d2sr.core import atomic_file
from d2sr.core.config import RECORDS, SECTIONS, ConfigError, read_file

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.csv"
BRANCH_FILE = "branch.json"
EVALUATION_FILE = "evaluation.json"
CHECKPOINT_FILE = "checkpoint.pt"
POLICY_FILE = "policy.pt"
EPISODE_LOG = "episodes.mcap"
LOCK_FILE = ".lock"
"""Held (flock) by the `d2sr train` that trains the run, for its life."""
PROVENANCE = "provenance"
"""The config.yaml table of start records: a list, oldest first."""
REQUIRED_COLUMNS = ("epoch", "env_steps", "test_success", "switched")
"""The metrics.csv columns every reader needs; the others are read by name where present."""


def read_config(run_dir: Path) -> dict[str, Any]:
    """config.yaml's tables, migrated to today's settings ({} when there is none); ValueError
    naming the file when it is not a run's config."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        return {}
    try:
        return read_file(path)
    except ConfigError as err:
        raise ValueError(str(err)) from None


def settings(run_dir: Path) -> dict[str, dict[str, Any]]:
    """The settings tables of config.yaml (no records)."""
    return {k: v for k, v in read_config(run_dir).items() if k in SECTIONS and isinstance(v, dict)}


def starts(run_dir: Path) -> list[dict[str, Any]]:
    """The run's start records, oldest first ([] for a run from before they were kept)."""
    records = read_config(run_dir).get(PROVENANCE) or []
    return [r for r in records if isinstance(r, dict)] if isinstance(records, list) else []


RESTART = "restart"
"""The key of a start record made by `d2sr train`'s supervisor after a service died: which
services it restarted and why (`service_restarts`)."""


def service_restarts(run_dir: Path) -> list[dict[str, Any]]:
    """The run's service restarts, oldest first: each start record that one made."""
    return [r[RESTART] for r in starts(run_dir) if isinstance(r.get(RESTART), dict)]


def next_start(run_dir: Path) -> int:
    """The index of the run's next start: its recorded starts, or for a run from before they
    were recorded, its episode logs (each start of the replay opened one)."""
    recorded = starts(run_dir)
    if recorded:
        return max(int(r.get("start", i)) for i, r in enumerate(recorded)) + 1
    return len(episode_logs(run_dir))


def episode_logs(run_dir: Path) -> list[Path]:
    return sorted(Path(run_dir).glob("episodes*.mcap"))


def has_epochs(metrics_csv: Path) -> bool:
    """Whether a metrics.csv holds an epoch: a header and at least one row."""
    with open(metrics_csv) as f:
        return sum(1 for line in f if line.strip()) > 1


def trained(run_dir: Path) -> tuple[int, int]:
    """(epochs, env steps) at the last row of the run's own metrics.csv ((0, 0) when it has none
    or cannot be read)."""
    try:
        curve = read_curve(Path(run_dir) / METRICS_FILE)
        return int(curve.epoch[-1]), int(curve.env_steps[-1])
    except (OSError, ValueError, IndexError):
        return 0, 0


def trained_epochs(run_dir: Path) -> int:
    """The last epoch in the run's own metrics.csv (0 when it has none or cannot be read)."""
    return trained(run_dir)[0]


def lock_held(run_dir: Path) -> bool:
    """Whether a live process holds the flock on `run_dir/.lock`: a shared non-blocking flock
    attempt, released at once. The file is opened read-only and never created."""
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:  # a file system without locks: nothing to tell from
        return False
    finally:
        os.close(fd)  # closing releases a lock this took
    return False


def missing_to_branch_from(prefix_dir: Path) -> str | None:
    """What a prefix run lacks for a branch to start from it (None: nothing): its settings, its
    checkpoint and its episode logs (the branch's replay starts with them). The last two are
    large files that a fresh clone of a results folder does not have."""
    prefix_dir = Path(prefix_dir)
    for name in (CONFIG_FILE, CHECKPOINT_FILE):
        if not (prefix_dir / name).is_file():
            return f"no {name} there"
    if not episode_logs(prefix_dir):
        return "no episodes*.mcap there (its replay's contents)"
    return None


def missing_to_resume(run_dir: Path) -> str | None:
    """What a stopped run lacks to go on as the run it was (None: nothing): once it has trained
    an epoch, its checkpoint and its episode logs (without them its replay would go on from an
    empty buffer); before that, a run from scratch its checkpoint all the same (a branch then
    starts from its prefix's). A prefix's files are `missing_to_branch_from`'s to judge."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_FILE).is_file():
        return f"no {CONFIG_FILE} there (not a d2sr run directory)"
    metrics, epochs = run_dir / METRICS_FILE, 0
    if metrics.is_file():
        try:
            # A header alone: a run stopped before its first epoch.
            epochs = int(read_curve(metrics).epoch[-1]) if has_epochs(metrics) else 0
        except (OSError, ValueError, KeyError) as err:
            return f"its {METRICS_FILE} cannot be read ({err})"
    branch = bool((read_config(run_dir).get("train") or {}).get("branch_from"))
    has_checkpoint = (run_dir / CHECKPOINT_FILE).is_file()
    if not has_checkpoint and (epochs or not branch):
        return f"no {CHECKPOINT_FILE} there" + (f" after {epochs} epochs" if epochs else "")
    if epochs and not episode_logs(run_dir):
        return f"no episodes*.mcap there after {epochs} epochs (its replay's contents)"
    if not has_checkpoint and episode_logs(run_dir):
        # A branch stopped in its first epoch: it would start from the prefix's networks with
        # episodes of its own already in the buffer, which no fresh branch has.
        return f"episodes of its own but no {CHECKPOINT_FILE} (stopped in its first epoch)"
    return None


def write_config(run_dir: Path, tables: dict[str, dict[str, Any]], records: list[dict[str, Any]]) -> Path:
    """config.yaml: the settings tables, then the start records (atomically: `d2sr experiment
    --status` and `d2sr report` may read it meanwhile)."""
    unknown = [k for k in tables if k not in SECTIONS]
    if unknown:
        raise ValueError(f"not settings tables: {unknown}")
    path = Path(run_dir) / CONFIG_FILE
    data: dict[str, Any] = {**tables, RECORDS[0]: records}
    atomic_file.write_text(path, yaml.safe_dump(data, sort_keys=False))
    return path


def read_json(path: Path) -> dict[str, Any] | None:
    """branch.json or evaluation.json as a mapping (None when absent); ValueError naming the
    file when it is unreadable."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read it ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a JSON object")
    return data


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """branch.json or evaluation.json, atomically: a report may read it meanwhile."""
    atomic_file.write_text(Path(path), json.dumps(data, indent=2) + "\n")
    return Path(path)


# --- the policy a path names -------------------------------------------------------------------

PolicyKind = Literal["checkpoint", "shipped"]
"""checkpoint: a learner checkpoint.pt (read with its run's config.yaml); shipped: a policy file."""


@dataclass(frozen=True)
class PolicyFile:
    """Where a trained policy is read from: `d2sr.load_policy`, `d2sr evaluate` and `d2sr export`
    all resolve a path through `locate_policy`, so they take the same paths."""

    path: Path
    """The file: a checkpoint.pt or a policy file."""
    run_dir: Path | None
    """Its run directory (config.yaml, evaluation.json and policy.pt beside it), where it has one: a
    checkpoint.pt's or policy.pt's folder; None for a policy file under another name."""
    kind: PolicyKind

    @property
    def what(self) -> str:
        """How messages name it."""
        return "checkpoint" if self.kind == "checkpoint" else "policy file"


def locate_policy(path: Path, prefer: Literal["run", "checkpoint", "shipped"] = "run") -> PolicyFile:
    """The policy `path` names: a run directory (its checkpoint.pt, else its policy.pt; `prefer`
    asks for one of them), a checkpoint.pt, or a policy file of any name. Nothing is read yet (no
    torch); ValueError naming the problem where the files it needs are not there."""
    path = Path(path)
    if path.is_dir():
        has_checkpoint, has_policy = (path / CHECKPOINT_FILE).is_file(), (path / POLICY_FILE).is_file()
        if prefer == "run" and not has_checkpoint and not has_policy:
            raise ValueError(f"{path}: neither {CHECKPOINT_FILE} nor {POLICY_FILE} there (not a d2sr run directory)")
        if prefer == "shipped" or (prefer == "run" and not has_checkpoint):
            if not has_policy:
                raise ValueError(f"{path}: no {POLICY_FILE} (write it with d2sr evaluate {path} --ship)")
            return PolicyFile(path / POLICY_FILE, path, "shipped")
        file, run_dir = path / CHECKPOINT_FILE, path
    elif path.is_file():
        if path.name != CHECKPOINT_FILE:
            return PolicyFile(path, path.parent if path.name == POLICY_FILE else None, "shipped")
        file, run_dir = path, path.parent
    else:
        raise ValueError(f"{path}: no such file or directory")
    for name in (CHECKPOINT_FILE, CONFIG_FILE):  # the checkpoint's obs noise is in config.yaml
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir}: no {name} (not a d2sr run directory)")
    return PolicyFile(file, run_dir, "checkpoint")


# --- metrics.csv, joined to a branch's prefix ---------------------------------------------------


@dataclass
class Curve:
    epoch: np.ndarray
    env_steps: np.ndarray
    test_success: np.ndarray
    switch_epoch: int | None
    """First epoch trained in the sparse phase after a switch, if any."""
    wall_time_s: np.ndarray | None = None
    """Cumulative wall time per row (NaN where the CSV has none); None if built without it."""
    prefix_rows: int = 0
    """Leading rows that come from the prefix run a branch continues (0: not branched)."""
    prefix: Path | None = None
    """The prefix run directory those rows came from."""
    trigger: tuple[str, ...] = ()
    """Per row: why the run switched or reset at that epoch's end or during it ('' if it did not; empty if the CSV has no column)."""
    moved: np.ndarray | None = None
    """Per row: the replay's episodes so far that moved the object (NaN where not recorded or no object)."""
    reached: np.ndarray | None = None
    """Per row: the replay's episodes so far that reached the goal (NaN where not recorded)."""
    updates: np.ndarray | None = None
    """Per row: the learner's updates so far (warm-ups included; NaN where not recorded)."""
    warmup_updates: np.ndarray | None = None
    """Per row: of those, the warm-up updates after resets so far (NaN where not recorded)."""

    def resets_after(self) -> list[int]:
        """Row indices at whose end a repeated reset (not the switch) happened."""
        return [i for i, text in enumerate(self.trigger) if text.startswith("reset")]

    @property
    def has_quality(self) -> bool:
        """Whether any row has the sample-quality indicators (runs before them have none)."""
        return self.reached is not None and bool(np.isfinite(self.reached).any())


def _float(text: str | None) -> float:
    """A CSV cell as a float; blank or missing cells are NaN (an epoch without a test)."""
    return float(text) if text not in (None, "") else float("nan")


def read_curve(metrics_csv: Path) -> Curve:
    """The learner's metrics.csv as arrays; ValueError naming what is missing. Columns are read
    by name, so columns added later are ignored and optional ones (wall_time_s) may be absent."""
    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{metrics_csv}: no epochs yet")
    for column in REQUIRED_COLUMNS:
        if column not in rows[0]:
            raise ValueError(f"{metrics_csv}: no {column!r} column")
    switched = [r["switched"].strip().lower() in ("1", "true") for r in rows]
    first = next((int(r["epoch"]) for r, s in zip(rows, switched, strict=True) if s), None)
    return Curve(
        epoch=np.array([int(r["epoch"]) for r in rows]),
        env_steps=np.array([float(r["env_steps"]) for r in rows]),
        test_success=np.array([_float(r["test_success"]) for r in rows]),
        switch_epoch=first,
        wall_time_s=np.array([_float(r.get("wall_time_s")) for r in rows]),
        trigger=tuple(r.get("trigger") or "" for r in rows),
        moved=np.array([_float(r.get("moved_episodes")) for r in rows]),
        reached=np.array([_float(r.get("reached_episodes")) for r in rows]),
        updates=np.array([_float(r.get("updates")) for r in rows]),
        warmup_updates=np.array([_float(r.get("warmup_updates")) for r in rows]),
    )


def branch_source(run_dir: Path) -> Path | None:
    """The prefix run directory a branch continues (config.yaml's `train.branch_from`), or None.

    The sibling of `run_dir` with the prefix's name comes first (experiments keep prefix and
    branches side by side, and a copy of the folder, e.g. docs/results/<exp>/, must read its
    own files), then the path as written. ValueError, naming the prefix, when neither exists.
    """
    train = read_config(run_dir).get("train") or {}
    branch_from = train.get("branch_from")
    if not branch_from:
        return None
    given = Path(branch_from)
    sibling = Path(run_dir).parent / given.name
    if sibling.is_dir():
        return sibling
    if given.is_dir():
        return given
    raise ValueError(f"{run_dir}: its prefix run {branch_from} (train.branch_from) is missing, nor is there {sibling}")


def read_run_curve(run_dir: Path, _seen: frozenset[Path] = frozenset()) -> Curve:
    """A run's metrics joined to its prefix's: for a branch, the prefix's rows with an epoch
    before the branch's first, then the branch's own. ValueError naming a missing prefix."""
    run_dir = Path(run_dir)
    own = read_curve(run_dir / METRICS_FILE)
    prefix_dir = branch_source(run_dir)
    if prefix_dir is None:
        return own
    if prefix_dir.resolve() in _seen | {run_dir.resolve()}:
        raise ValueError(f"{run_dir}: train.branch_from forms a cycle through {prefix_dir}")
    if not (prefix_dir / METRICS_FILE).is_file():
        raise ValueError(f"{run_dir}: its prefix run {prefix_dir} has no {METRICS_FILE}")
    # A prefix may itself be a branch; its joined curve is what this branch continues.
    prefix = read_run_curve(prefix_dir, _seen | {run_dir.resolve()})
    keep = prefix.epoch < own.epoch[0]
    n = int(keep.sum())
    switch = prefix.switch_epoch if prefix.switch_epoch is not None and prefix.switch_epoch < own.epoch[0] else None
    return Curve(
        epoch=np.concatenate([prefix.epoch[keep], own.epoch]),
        env_steps=np.concatenate([prefix.env_steps[keep], own.env_steps]),
        test_success=np.concatenate([prefix.test_success[keep], own.test_success]),
        switch_epoch=switch if switch is not None else own.switch_epoch,
        wall_time_s=np.concatenate([_walls(prefix)[keep], _walls(own)]),
        prefix_rows=n,
        prefix=prefix_dir,
        trigger=(*_triggers(prefix)[:n], *_triggers(own)),
        moved=np.concatenate([_column(prefix.moved, prefix)[keep], _column(own.moved, own)]),
        reached=np.concatenate([_column(prefix.reached, prefix)[keep], _column(own.reached, own)]),
        updates=np.concatenate([_column(prefix.updates, prefix)[keep], _column(own.updates, own)]),
        warmup_updates=np.concatenate([_column(prefix.warmup_updates, prefix)[keep], _column(own.warmup_updates, own)]),
    )


def _column(values: np.ndarray | None, curve: Curve) -> np.ndarray:
    return values if values is not None else np.full(len(curve.epoch), np.nan)


def _triggers(curve: Curve) -> tuple[str, ...]:
    return curve.trigger if curve.trigger else ("",) * len(curve.epoch)


def _walls(curve: Curve) -> np.ndarray:
    return curve.wall_time_s if curve.wall_time_s is not None else np.full(len(curve.epoch), np.nan)
