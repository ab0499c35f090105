"""A run directory's files, read and written here and nowhere else (docs/design.md §8).

    <run>/config.yaml      the resolved settings of `d2sr train` and each service, and
                           `provenance`: one record per start (d2sr.core.provenance)
    <run>/metrics.csv      the learner's epochs (services/learner/reporting.py writes it)
    <run>/branch.json      what a branch started from (the learner writes it)
    <run>/evaluation.json  `d2sr evaluate`'s result
    <run>/checkpoint.pt    the learner's checkpoint (large, not shipped)
    <run>/episodes*.mcap   the replay's episode logs, one per start (large, not shipped)

A config.yaml from an earlier version is read through `config.migrate`, so old runs resume.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import yaml

from d2sr.core.config import RECORDS, SECTIONS, ConfigError, read_file

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.csv"
BRANCH_FILE = "branch.json"
EVALUATION_FILE = "evaluation.json"
CHECKPOINT_FILE = "checkpoint.pt"
EPISODE_LOG = "episodes.mcap"
LOCK_FILE = ".lock"
"""Held (flock) by the `d2sr train` that trains the run, for its life."""
PROVENANCE = "provenance"
"""The config.yaml table of start records: a list, oldest first."""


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


def next_start(run_dir: Path) -> int:
    """The index of the run's next start: its recorded starts, or for a run from before they
    were recorded, its episode logs (each start of the replay opened one)."""
    recorded = starts(run_dir)
    if recorded:
        return max(int(r.get("start", i)) for i, r in enumerate(recorded)) + 1
    return len(episode_logs(run_dir))


def episode_logs(run_dir: Path) -> list[Path]:
    return sorted(Path(run_dir).glob("episodes*.mcap"))


def write_config(run_dir: Path, tables: dict[str, dict[str, Any]], records: list[dict[str, Any]]) -> Path:
    """config.yaml: the settings tables, then the start records (atomically: `d2sr experiment
    --status` and `d2sr report` may read it meanwhile)."""
    unknown = [k for k in tables if k not in SECTIONS]
    if unknown:
        raise ValueError(f"not settings tables: {unknown}")
    path = Path(run_dir) / CONFIG_FILE
    data: dict[str, Any] = {**tables, RECORDS[0]: records}
    _write_atomically(path, yaml.safe_dump(data, sort_keys=False))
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
    _write_atomically(Path(path), json.dumps(data, indent=2) + "\n")
    return Path(path)


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
