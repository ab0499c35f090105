"""Experiment tracking of one run (`d2sr train --track tensorboard|wandb|mlflow`, CleanRL's
`--track`): the resolved config as hyper-parameters, the run's commit, each epoch's row of
metrics.csv as scalars, and at the end curve.png, metrics.csv and the final numbers; `d2sr
evaluate` adds its evaluation.json to the same tracked run.

`d2sr train` tracks (it knows when a run starts, each epoch lands and the run ends), from the
run directory alone, so the learner stays as it is: its TensorBoard scalars are the run's
whichever tracker is chosen. `tracking.json` in the run directory names the tracked run (its W&B
id, its MLflow run id) and the last epoch sent, so a resume goes on in the same tracked run
without sending an epoch twice.

W&B and MLflow are optional extras (`pip install d2sr[track]`); their own environment variables
choose where runs go (WANDB_MODE=offline, MLFLOW_TRACKING_URI); without one, MLflow writes a
local store beside the run directories (`mlflow.db`, artefacts in `mlartifacts/`: `mlflow ui
--backend-store-uri sqlite:///runs/mlflow.db`).
"""

from __future__ import annotations

import csv
import importlib
import importlib.util
import logging
import math
import os
import typing
import uuid
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any, Literal, Protocol

import numpy as np

from d2sr.core import provenance
from d2sr.core import run_dir as run_files

log = logging.getLogger("d2sr.tracking")

TrackerName = Literal["tensorboard", "wandb", "mlflow"]
TRACKERS: tuple[str, ...] = typing.get_args(TrackerName)
TRACKING_FILE = "tracking.json"
PROJECT = "d2sr"
"""The W&B project and MLflow experiment of every tracked run."""


class TrackingError(RuntimeError):
    """A tracker that cannot start here (its package is not installed, its store refuses)."""


class Backend(Protocol):
    """What one tracking library is told; `Tracker` decides when and what."""

    def params(self, params: Mapping[str, Any], tags: Mapping[str, str]) -> None: ...
    def scalars(self, values: Mapping[str, float], step: int) -> None: ...
    def artefact(self, path: Path) -> None: ...
    def close(self, final: Mapping[str, float]) -> None: ...


def flat_params(config: Mapping[str, Any]) -> dict[str, Any]:
    """A run's config.yaml tables as `table.key` hyper-parameters (lists as text), its records left out."""
    params: dict[str, Any] = {}
    for table, values in config.items():
        if table in run_files.RECORDS or not isinstance(values, Mapping):
            continue
        for key, value in values.items():
            params[f"{table}.{key}"] = value if isinstance(value, bool | int | float | str) else str(value)
    return params


def numeric_row(row: Mapping[str, str]) -> dict[str, float]:
    """The finite numbers of a metrics.csv row (an epoch without test episodes has NaN there)."""
    values = {}
    for key, text in row.items():
        try:
            value = float(text)
        except (TypeError, ValueError):
            continue  # e.g. the `trigger` text
        if math.isfinite(value):
            values[key] = value
    return values


class Tracker:
    """One run's tracking through `backend`, kept in step with its run directory."""

    def __init__(self, run_dir: Path, backend: Backend, state: dict[str, Any]) -> None:
        self.run_dir = Path(run_dir)
        self.backend = backend
        self.state = state

    def _save(self) -> None:
        run_files.write_json(self.run_dir / TRACKING_FILE, self.state)

    def start(self) -> None:
        """The resolved config as hyper-parameters (once: a resume keeps the first start's, as
        MLflow's parameters cannot change) and the commit(s) of every start as tags."""
        commits = ",".join(provenance.commits(run_files.starts(self.run_dir)))
        params = {} if self.state.get("params_sent") else flat_params(run_files.read_config(self.run_dir))
        self.backend.params(params, {"git_commit": commits, "run": self.run_dir.name})
        self.state["params_sent"] = True
        self._save()

    def epochs(self) -> int:
        """Send the epochs of metrics.csv not sent yet; how many were sent."""
        path = self.run_dir / run_files.METRICS_FILE
        if not path.is_file():
            return 0
        with open(path, newline="") as f:
            rows = [row for row in csv.DictReader(f) if int(row["epoch"]) > self.state.get("epoch", 0)]
        for row in rows:
            values = numeric_row(row)
            self.backend.scalars(values, int(values["epoch"]))
            self.state["epoch"] = int(values["epoch"])
        if rows:
            self._save()
        return len(rows)

    def finish(self) -> None:
        """The epochs left, then curve.png, metrics.csv and evaluation.json (those there) as
        artefacts, and the final numbers; the tracked run is closed."""
        self.epochs()
        final: dict[str, float] = {}
        for name in ("curve.png", run_files.METRICS_FILE, run_files.EVALUATION_FILE):
            if (self.run_dir / name).is_file():
                self.backend.artefact(self.run_dir / name)
        try:
            curve = run_files.read_curve(self.run_dir / run_files.METRICS_FILE)
            final.update(epochs=float(curve.epoch[-1]), env_steps=float(curve.env_steps[-1]))
            tested = curve.test_success[np.isfinite(curve.test_success)]
            if len(tested):
                final["final_test_success"] = float(tested[-1])
        except (OSError, ValueError, IndexError):
            pass
        try:
            evaluation = run_files.read_json(self.run_dir / run_files.EVALUATION_FILE)
        except ValueError:
            evaluation = None
        if evaluation is not None and isinstance(evaluation.get("success_rate"), int | float):
            final["evaluate_success_rate"] = float(evaluation["success_rate"])
        self.backend.close(final)
        self._save()


def open_tracker(name: str, run_dir: Path) -> Tracker:
    """The tracker `name` for the run in `run_dir`, going on in its tracked run where
    tracking.json names one. TrackingError where it cannot start."""
    if name not in TRACKERS:
        raise TrackingError(f"unknown tracker {name!r}; expected one of {list(TRACKERS)}")
    run_dir = Path(run_dir)
    try:
        state = run_files.read_json(run_dir / TRACKING_FILE) or {}
    except ValueError:
        state = {}  # unreadable: a new tracked run rather than none
    if state.get("tracker") not in (None, name):
        raise TrackingError(f"{run_dir} is tracked with {state['tracker']}, not {name}")
    state["tracker"] = name
    backend = {"tensorboard": _TensorBoard, "wandb": _Wandb, "mlflow": _Mlflow}[name](run_dir, state)
    return Tracker(run_dir, backend, state)


def track_evaluation(run_dir: Path) -> bool:
    """A run trained with --track: its evaluation.json (and final numbers) into the same
    tracked run. Whether it was tracked; a tracker's failure is logged, not raised."""
    run_dir = Path(run_dir)
    try:
        name = (run_files.read_config(run_dir).get("train") or {}).get("track")
    except (OSError, ValueError):
        return False
    if not name:
        return False
    try:
        open_tracker(name, run_dir).finish()
    except Exception as err:  # a tracker's own failure (network, store) must not lose the evaluation
        log.error("could not add the evaluation to the %s run: %s", name, err)
    return True


def check_installed(name: str) -> None:
    """TrackingError, naming the install, where the tracker's package (named as the tracker) is
    missing: said before a run starts."""
    if importlib.util.find_spec(name) is None:
        raise TrackingError(f"--track {name} needs the {name} package: pip install 'd2sr[track]'")


def _imported(name: str) -> ModuleType:
    """The tracker's package, imported; TrackingError as check_installed's where it cannot be."""
    check_installed(name)
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise TrackingError(f"--track {name}: {err}; pip install 'd2sr[track]'") from None


class _TensorBoard:
    """Hyper-parameters (the HParams tab) and artefacts beside the learner's own scalars in tb/."""

    def __init__(self, run_dir: Path, state: dict[str, Any]) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.logdir = run_dir / "tb"
        self.writer = SummaryWriter(str(self.logdir))
        self.hparams: dict[str, Any] = {}

    def params(self, params: Mapping[str, Any], tags: Mapping[str, str]) -> None:
        self.hparams = {**(params or flat_params(run_files.read_config(self.logdir.parent))), **tags}
        self.writer.add_text("config", "\n".join(f"    {k} = {v}" for k, v in self.hparams.items()))

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        pass  # the learner writes every epoch's scalars to tb/ itself

    def artefact(self, path: Path) -> None:
        if path.suffix == ".png":
            import matplotlib.image

            self.writer.add_image(path.stem, matplotlib.image.imread(path)[..., :3], dataformats="HWC")
        elif path.suffix == ".json":
            self.writer.add_text(path.stem, path.read_text())

    def close(self, final: Mapping[str, float]) -> None:
        if not self.hparams:  # `d2sr evaluate` adding to a run: its params were sent at the start
            self.hparams = flat_params(run_files.read_config(self.logdir.parent))
        # Into tb/ itself (run_name "."), so the HParams tab shows the learner's scalars beside them.
        self.writer.add_hparams(self.hparams, {f"final/{k}": v for k, v in final.items()}, run_name=".")
        self.writer.close()


class _Wandb:
    def __init__(self, run_dir: Path, state: dict[str, Any]) -> None:
        self.wandb = wandb = _imported("wandb")
        state.setdefault("id", uuid.uuid4().hex[:12])  # kept in tracking.json: a resume goes on in it
        quiet = wandb.Settings(quiet=True, console="off")  # the progress bar is the console's
        self.run = wandb.init(
            project=PROJECT, name=run_dir.name, id=state["id"], resume="allow", dir=str(run_dir), settings=quiet
        )

    def params(self, params: Mapping[str, Any], tags: Mapping[str, str]) -> None:
        self.run.config.update(dict(params), allow_val_change=True)
        self.run.config.update(dict(tags), allow_val_change=True)

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        self.run.log(dict(values), step=step)

    def artefact(self, path: Path) -> None:
        self.run.save(str(path), base_path=str(path.parent), policy="now")

    def close(self, final: Mapping[str, float]) -> None:
        for key, value in final.items():
            self.run.summary[key] = value
        self.run.finish()


class _Mlflow:
    def __init__(self, run_dir: Path, state: dict[str, Any]) -> None:
        self.mlflow = mlflow = _imported("mlflow")
        for name in ("mlflow", "alembic"):  # their INFO lines (database set-up) are not the user's
            logging.getLogger(name).setLevel(logging.WARNING)
        experiment_id = None
        if not os.environ.get("MLFLOW_TRACKING_URI"):  # a local store that every run of the folder shares
            folder = run_dir.parent.resolve()
            mlflow.set_tracking_uri(f"sqlite:///{folder / 'mlflow.db'}")
            found = mlflow.get_experiment_by_name(PROJECT)
            experiment_id = found.experiment_id if found else None
            if experiment_id is None:
                artefacts = (folder / "mlartifacts").as_uri()
                experiment_id = mlflow.create_experiment(PROJECT, artifact_location=artefacts)
        else:
            experiment_id = mlflow.set_experiment(PROJECT).experiment_id
        self.run = mlflow.start_run(
            run_id=state.get("id"), experiment_id=experiment_id, run_name=None if state.get("id") else run_dir.name
        )
        state["id"] = self.run.info.run_id
        state["tracking_uri"] = mlflow.get_tracking_uri()

    def params(self, params: Mapping[str, Any], tags: Mapping[str, str]) -> None:
        if params:
            self.mlflow.log_params({k: str(v)[:6000] for k, v in params.items()})  # MLflow's longest value
        self.mlflow.set_tags(dict(tags))

    def scalars(self, values: Mapping[str, float], step: int) -> None:
        self.mlflow.log_metrics(dict(values), step=step)

    def artefact(self, path: Path) -> None:
        self.mlflow.log_artifact(str(path))

    def close(self, final: Mapping[str, float]) -> None:
        if final:
            self.mlflow.log_metrics({f"final_{k}": v for k, v in final.items()})
        self.mlflow.end_run()
