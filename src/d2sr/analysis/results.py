"""An experiment folder's results as `d2sr report` reads them: its run directories (those with
a config.yaml), each one's curve joined to its prefix's and its evaluation.json, and the
selection of variants and seeds a report covers. Every number comes from the files."""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d2sr.analysis.labels import display_name, group_order, run_label, run_seed
from d2sr.core import provenance
from d2sr.core import run_dir as run_files
from d2sr.core.python_logging import one_line
from d2sr.core.run_dir import CONFIG_FILE, EVALUATION_FILE, METRICS_FILE, Curve, read_config, read_run_curve

log = logging.getLogger("d2sr.report")


@dataclass
class Evaluation:
    """A run's evaluation.json (written by `d2sr evaluate`)."""

    success_rate: float
    ci95: tuple[float, float] | None
    episodes: int | None
    mean_final_distance: float | None


@dataclass
class Run:
    """One run directory as the report sees it."""

    run_dir: Path
    train: dict[str, Any]
    """config.yaml's train table."""
    curve: Curve
    """metrics.csv joined to the prefix's (see read_run_curve)."""
    evaluation: Evaluation | None
    is_prefix: bool = False
    """Another run of the folder branches from this one."""
    commits: tuple[str, ...] = ()
    """The commits its starts ran (provenance.commits); empty for a run from before they were recorded."""

    @property
    def name(self) -> str:
        return self.run_dir.name

    @property
    def label(self) -> str:
        return run_label(self.run_dir)

    @property
    def own(self) -> slice:
        """The rows of this run's own metrics.csv within its joined curve."""
        return slice(self.curve.prefix_rows, None)


@dataclass
class ExperimentResults:
    experiment_dir: Path
    runs: list[Run]
    skipped: list[str]
    """Run directories left out, with why."""
    select: Selection | None = None
    """The variants and seeds the report was asked for (None: the whole folder)."""

    @property
    def variants(self) -> dict[str, list[Run]]:
        """The non-prefix runs by variant label, in label order."""
        groups: dict[str, list[Run]] = defaultdict(list)
        for run in self.runs:
            if not run.is_prefix:
                groups[run.label].append(run)
        return dict(sorted(groups.items(), key=lambda item: group_order(display_name(item[0]))))


def run_dirs(experiment_dir: Path) -> list[Path]:
    """The subfolders of `experiment_dir` that hold a config.yaml, by name."""
    return sorted(p for p in Path(experiment_dir).iterdir() if p.is_dir() and (p / CONFIG_FILE).is_file())


def read_evaluation(path: Path) -> Evaluation:
    """evaluation.json; ValueError naming the file when it is unreadable or has no success_rate."""
    try:
        data = run_files.read_json(path)
        if data is None:
            raise FileNotFoundError("no such file")
        ci = data.get("ci95")
        return Evaluation(
            success_rate=float(data["success_rate"]),
            ci95=(float(ci[0]), float(ci[1])) if ci is not None else None,
            episodes=int(data["episodes"]) if data.get("episodes") is not None else None,
            mean_final_distance=(
                float(data["mean_final_distance"]) if data.get("mean_final_distance") is not None else None
            ),
        )
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as err:
        raise ValueError(f"{path}: not a d2sr evaluation ({one_line(err)})") from None


def has_finished(run_dir: Path) -> bool:
    """Whether the run trained the epochs its config.yaml plans (train.epochs)."""
    planned = (read_config(run_dir).get("train") or {}).get("epochs")
    return bool(planned) and run_files.trained_epochs(run_dir) >= int(planned)


@dataclass(frozen=True)
class Selection:
    """Which runs of a folder a report covers: variant labels and seeds (None: all), as the
    run directories are named (<label>-s<seed>). A selected branch brings its prefix along."""

    labels: frozenset[str] | None = None
    seeds: frozenset[int] | None = None
    finished: bool = False
    """Only runs that trained all their epochs (config.yaml's train.epochs): a report of an
    experiment still running that shows no half-trained run."""

    def describe(self) -> str:
        """'finished runs; variants a, b; seeds 1, 2, 3', for the report's first lines."""
        parts = ["finished runs"] if self.finished else []
        if self.labels is not None:
            parts.append("variants " + ", ".join(sorted(self.labels)))
        if self.seeds is not None:
            parts.append("seeds " + ", ".join(map(str, sorted(self.seeds))))
        return "; ".join(parts)

    def __call__(self, dirs: list[Path]) -> list[Path]:
        # Each folder's prefix, read once (a missing one is collect's error, should its branch be chosen).
        source_of: dict[Path, Path] = {}
        for d in dirs:
            try:
                source = run_files.branch_source(d)
            except ValueError:
                continue
            if source is not None:
                source_of[d.resolve()] = source.resolve()
        # A prefix is no variant: it comes along with a chosen branch, or not at all.
        prefixes = set(source_of.values())
        chosen = [
            d.resolve()
            for d in dirs
            if d.resolve() not in prefixes
            and (self.labels is None or run_label(d) in self.labels)
            and (self.seeds is None or run_seed(d) in self.seeds)
            and (not self.finished or has_finished(d))
        ]
        kept = set(chosen)
        for d in chosen:  # and the prefixes they continue, however deep, within the folder
            while (d := source_of.get(d)) is not None and d not in kept:
                kept.add(d)
        return [d for d in dirs if d.resolve() in kept]


def collect(experiment_dir: Path, select: Selection | None = None) -> ExperimentResults:
    """Every run directory under `experiment_dir` (those `select` picks), read. ValueError when
    there is none with metrics."""
    experiment_dir = Path(experiment_dir)
    if not experiment_dir.is_dir():
        raise ValueError(f"{experiment_dir}: no such directory")
    dirs = run_dirs(experiment_dir)
    if not dirs:
        raise ValueError(f"{experiment_dir}: no run directories (subfolders with a {CONFIG_FILE})")
    if select is not None:
        dirs = select(dirs)
        if not dirs:
            raise ValueError(f"{experiment_dir}: no run directory of the variants and seeds asked for")
    runs, skipped = [], []
    for run_dir in dirs:
        metrics = run_dir / METRICS_FILE
        if not metrics.is_file() or not run_files.has_epochs(metrics):
            why = f"no {METRICS_FILE}" if not metrics.is_file() else f"no epochs in {METRICS_FILE} yet"
            log.warning("%s: %s; left out of the report", run_dir, why)
            skipped.append(f"{run_dir.name} ({why})")
            continue
        evaluation = run_dir / EVALUATION_FILE
        runs.append(
            Run(
                run_dir=run_dir,
                train=read_config(run_dir).get("train") or {},
                curve=read_run_curve(run_dir),
                evaluation=read_evaluation(evaluation) if evaluation.is_file() else None,
                commits=tuple(provenance.commits(starts)) if (starts := run_files.starts(run_dir)) else (),
            )
        )
    if not runs:
        raise ValueError(f"{experiment_dir}: no run directory has metrics yet ({', '.join(skipped)})")
    prefixes = {r.curve.prefix.resolve() for r in runs if r.curve.prefix is not None}
    for run in runs:
        run.is_prefix = run.run_dir.resolve() in prefixes
    return ExperimentResults(experiment_dir, runs, skipped, select)
