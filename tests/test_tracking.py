"""`--track tensorboard|wandb|mlflow`: real FetchReach runs tracked to each (W&B offline, MLflow
on its local SQLite store), a resume going on in the same tracked run, and `d2sr evaluate`
adding its evaluation to it."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest
import yaml
from support.processes import SMALL_RUN, free_port
from support.processes import run_d2sr as d2sr

from d2sr.core import provenance
from d2sr.core import run_dir as run_files
from d2sr.core.config import parse_args
from d2sr.core.tracking import flat_params, numeric_row
from d2sr.experiments import ExperimentConfig, plan
from d2sr.experiments.reuse import planned_settings


def test_config_tables_become_dotted_hyper_parameters() -> None:
    config = {
        "train": {"method": "d2sr", "epochs": 3, "overrides": ["replay.her_k=2"], "resume": None},
        "learner": {"hidden_sizes": [64, 64], "polyak": 0.95, "resume": False},
        "provenance": [{"commit": "abc"}],  # a record of what happened, not a setting
    }
    assert flat_params(config) == {
        "train.method": "d2sr",
        "train.epochs": 3,
        "train.overrides": "['replay.her_k=2']",
        "train.resume": "None",
        "learner.hidden_sizes": "[64, 64]",
        "learner.polyak": 0.95,
        "learner.resume": False,
    }


def test_a_metrics_row_sends_its_finite_numbers() -> None:
    row = {"epoch": "3", "test_success": "nan", "critic_loss": "0.25", "trigger": "plateau", "phase": "1"}
    assert numeric_row(row) == {"epoch": 3.0, "critic_loss": 0.25, "phase": 1.0}


def test_an_experiment_tracks_every_run(tmp_path: Path) -> None:
    cfg = parse_args(ExperimentConfig, ["baselines", "--runs-dir", str(tmp_path), "--track", "mlflow"], prog="t")
    assert {planned_settings(cfg, run)["train"]["track"] for run in plan(cfg)} == {"mlflow"}


def test_an_unknown_tracker_is_refused_before_anything_starts(tmp_path: Path) -> None:
    out = d2sr("train", "--runs-dir", str(tmp_path), "--run", "r", "--track", "comet")
    assert out.returncode == 2 and "comet" in out.stderr and not (tmp_path / "r").exists()


def tracked_run(tmp_path: Path, tracker: str, *extra: str, resume: bool = False) -> Path:
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL_RUN)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "WANDB_"))}
    env.update(WANDB_MODE="offline", WANDB_SILENT="true")
    common = ["--no-multicast", "--hub", f"tcp/127.0.0.1:{free_port()}"]
    run_dir = tmp_path / tracker
    if resume:
        args = ["train", "--resume", str(run_dir), *common, *extra]
    else:
        args = ["train", "--env", "FetchReach-v4", "--profile", "cpu", "--actors", "1", "--config", str(settings),
                "--run", tracker, "--runs-dir", str(tmp_path), "--switch-epoch", "1", "--track", tracker, *common,
                *extra]  # fmt: skip
    out = d2sr(*args, env=env, timeout=400)
    assert out.returncode == 0 and "done:" in out.stdout, out.stdout + out.stderr
    assert "untracked" not in out.stderr and "tracking failed" not in out.stderr, out.stderr
    return run_dir


def commits_of(run_dir: Path) -> str:
    return ",".join(provenance.commits(run_files.starts(run_dir)))


def epochs_of(run_dir: Path) -> list[int]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return [int(row["epoch"]) for row in csv.DictReader(f)]


@pytest.mark.slow
def test_mlflow_gets_config_commit_each_epoch_once_artefacts_and_the_evaluation(tmp_path: Path) -> None:
    mlflow = pytest.importorskip("mlflow")
    run_dir = tracked_run(tmp_path, "mlflow", "--epochs", "2")
    tracked_run(tmp_path, "mlflow", "--epochs", "3", resume=True)  # the same MLflow run goes on
    out = d2sr("evaluate", str(run_dir), "--episodes", "3")
    assert out.returncode == 0, out.stderr

    state = yaml.safe_load((run_dir / "tracking.json").read_text())
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("d2sr").experiment_id])
    assert [r.info.run_id for r in runs] == [state["id"]] and runs[0].info.run_name == "mlflow"
    run = runs[0]
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert run.data.params["learner.batch_size"] == str(config["learner"]["batch_size"]) == "64"
    assert run.data.params["train.method"] == "d2sr" and run.data.params["train.epochs"] == "2"  # the first start's
    assert run.data.tags["git_commit"] == commits_of(run_dir)
    history = client.get_metric_history(run.info.run_id, "test_success")
    assert [m.step for m in history] == epochs_of(run_dir) == [1, 2, 3]  # each epoch once, across the resume
    with open(run_dir / "metrics.csv", newline="") as f:
        assert [m.value for m in history] == [float(row["test_success"]) for row in csv.DictReader(f)]
    evaluation = yaml.safe_load((run_dir / "evaluation.json").read_text())
    assert run.data.metrics["final_evaluate_success_rate"] == evaluation["success_rate"]
    assert run.data.metrics["final_epochs"] == 3.0
    artefacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert artefacts == {"curve.png", "metrics.csv", "evaluation.json"}


@pytest.mark.slow
def test_tensorboard_gets_hparams_beside_the_learners_scalars(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
    from tensorboard.plugins.hparams import plugin_data_pb2

    run_dir = tracked_run(tmp_path, "tensorboard", "--epochs", "2")
    events = EventMultiplexer().AddRunsFromDirectory(str(run_dir / "tb"))
    events.Reload()
    assert list(events.Runs()) == ["."]  # one TensorBoard run: the HParams tab links its scalars
    tags = events.Runs()["."]
    assert {"learner/test_success", "final/final_test_success", "final/epochs"} <= set(tags["scalars"])
    assert tags["images"] == ["curve"]
    content = events.PluginRunToTagToContent("hparams")["."]
    start = next(
        data.session_start_info
        for data in (plugin_data_pb2.HParamsPluginData.FromString(c) for c in content.values())
        if data.HasField("session_start_info")
    )
    hparams = {k: v.string_value or v.number_value for k, v in start.hparams.items()}
    assert hparams["learner.batch_size"] == 64 and hparams["train.method"] == "d2sr"
    assert hparams["git_commit"] == commits_of(run_dir)


@pytest.mark.slow
def test_wandb_offline_run_holds_config_scalars_and_artefacts(tmp_path: Path) -> None:
    pytest.importorskip("wandb")
    run_dir = tracked_run(tmp_path, "wandb", "--epochs", "2")
    state = yaml.safe_load((run_dir / "tracking.json").read_text())
    (offline,) = (run_dir / "wandb").glob(f"offline-run-*-{state['id']}")
    assert {p.name for p in (offline / "files").iterdir()} >= {"curve.png", "metrics.csv"}
    log = (offline / f"run-{state['id']}.wandb").read_bytes()  # its records, to sync later
    for text in (b"learner.batch_size", b"train.method", b"git_commit", b"test_success", b"critic_loss"):
        assert text in log, text
    assert state["epoch"] == 2
