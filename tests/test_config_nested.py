"""Nested settings groups, flat everywhere users meet them: the flags, `--set`, the files and
every run's stored config.yaml (docs/results: older runs must still resume and be reused)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
from pathlib import Path

import pytest

from d2sr.core.config import (
    ActorConfig,
    ConfigError,
    LearnerConfig,
    MethodSettings,
    RateSettings,
    ReplayConfig,
    ServiceConfig,
    StreamSettings,
    SwitchSettings,
    group_of,
    parse_args,
    read_file,
    resolve,
    section_of,
    settings,
    to_dict,
)
from d2sr.experiments.config import ExperimentConfig, PlannedRewards, PlannedSwitch
from d2sr.training.config import TrainConfig, service_configs

REPO = Path(__file__).resolve().parent.parent
STORED = sorted((REPO / "docs" / "results").glob("*/*/config.yaml"))
SERVICES: tuple[type[ServiceConfig], ...] = (ReplayConfig, ActorConfig, LearnerConfig)


def test_a_service_holds_its_groups_nested_and_names_their_settings_flat() -> None:
    learner = LearnerConfig.flat(epochs=3, switch_epoch=2, method="d2s", batch_size=64)
    assert learner.switch == SwitchSettings(epochs=3, switch_epoch=2)
    assert learner.rewards == MethodSettings(method="d2s") and learner.batch_size == 64
    assert settings(LearnerConfig)["epochs"].group == "switch" and settings(LearnerConfig)["batch_size"].group is None
    assert ReplayConfig.flat(start=2).streams == StreamSettings(start=2)
    flat = to_dict(learner)
    assert (flat["epochs"], flat["switch_epoch"], flat["method"], flat["batch_size"]) == (3, 2, "d2s", 64)
    assert not {"switch", "rewards"} & flat.keys()
    with pytest.raises(TypeError, match="LearnerConfig has no setting 'nope'"):
        LearnerConfig.flat(nope=1)


def test_a_nested_groups_flags_stay_flat(capsys: pytest.CaptureFixture) -> None:
    cfg = parse_args(LearnerConfig, ["--epochs", "4", "--switch-epoch", "2", "--method", "d2s"], prog="t")
    assert (cfg.switch.epochs, cfg.switch.switch_epoch, cfg.rewards.method) == (4, 2, "d2s")
    replay = parse_args(ReplayConfig, ["--updates-per-episode", "8", "--start", "1", "--method", "dense"], prog="t")
    assert (replay.rate.updates_per_episode, replay.streams.start, replay.rewards.method) == (8.0, 1, "dense")
    with pytest.raises(SystemExit):
        parse_args(LearnerConfig, ["--switch.epochs", "4"], prog="t")
    capsys.readouterr()
    help_text = io.StringIO()
    with contextlib.redirect_stdout(help_text), pytest.raises(SystemExit):
        parse_args(LearnerConfig, ["--help"], prog="d2sr-learner")
    assert "--switch-epoch" in help_text.getvalue() and "--switch." not in help_text.getvalue()
    assert "--dense-reward" in help_text.getvalue() and "--rewards." not in help_text.getvalue()


def test_d2sr_train_hands_its_flat_groups_on_whole(tmp_path: Path) -> None:
    train = parse_args(
        TrainConfig, ["--epochs", "5", "--switch-epoch", "2", "--method", "d2s", "--seed", "3"], prog="t"
    )
    assert group_of(train, SwitchSettings) == SwitchSettings(epochs=5, switch_epoch=2)
    services = service_configs(dataclasses.replace(train, runs_dir=tmp_path), resuming=False, check=lambda s: None)
    assert services.learner.switch == group_of(train, SwitchSettings)
    assert services.learner.rewards == services.replay.rewards == MethodSettings(method="d2s")
    assert services.replay.rewards is not services.learner.rewards  # each its own
    with pytest.raises(ConfigError, match="--set replay.method: d2sr train gives it; use --method"):
        service_configs(dataclasses.replace(train, overrides=("replay.method=dense",)), resuming=False)
    with pytest.raises(ConfigError, match=r"--set actor.start: d2sr train gives it; it comes from the run"):
        service_configs(dataclasses.replace(train, overrides=("actor.start=1",)), resuming=False)


def _help(cls: type[ServiceConfig], *argv: str) -> str:
    """`--help` of `cls`'s command as one line of words (tyro's boxes and wrapping gone)."""
    text = io.StringIO()
    with contextlib.redirect_stdout(text), pytest.raises(SystemExit):
        parse_args(cls, [*argv, "--help"], prog="d2sr")
    return " ".join(text.getvalue().replace("│", " ").split())


def test_train_and_experiment_hold_their_groups_nested_with_flat_flags(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    argv = ["--epochs", "6", "--switch-epoch", "3", "--updates-per-episode", "8", "--runs-dir", str(tmp_path)]
    train = parse_args(TrainConfig, [*argv, "--method", "d2s", "--resets", "2"], prog="t")
    assert train.switch == SwitchSettings(epochs=6, switch_epoch=3, resets=2)
    assert train.rate == RateSettings(updates_per_episode=8.0) and train.rewards == MethodSettings(method="d2s")
    assert settings(TrainConfig)["dense_reward"].group == "rewards" and settings(TrainConfig)["seed"].group is None
    assert TrainConfig.flat(resets=3, seed=1).switch.resets == 3
    flat = to_dict(train)  # a run's config.yaml
    assert (flat["epochs"], flat["resets"], flat["updates_per_episode"], flat["method"]) == (6, 2, 8.0, "d2s")
    assert not {"switch", "rate", "rewards"} & flat.keys()
    with pytest.raises(SystemExit):
        parse_args(TrainConfig, ["--switch.epochs", "4"], prog="t")

    experiment = parse_args(ExperimentConfig, ["baselines", *argv, "--dry-run"], prog="t")
    assert isinstance(experiment.switch, PlannedSwitch) and isinstance(experiment.rewards, PlannedRewards)
    assert (experiment.switch.epochs, experiment.switch.switch_epoch, experiment.rate.updates_per_episode) == (6, 3, 8)
    assert group_of(experiment, SwitchSettings) == SwitchSettings(epochs=6, switch_epoch=3)  # a plain one for a service
    with pytest.raises(SystemExit):
        parse_args(ExperimentConfig, ["baselines", *argv, "--resets", "2"], prog="t")
    assert "--resets 2: the experiment gives each run its resets from its plan" in capsys.readouterr().err

    # The same flat flags; the experiment's four planned ones with help of its own.
    train_help, experiment_help = _help(TrainConfig), _help(ExperimentConfig, "baselines")
    for text in (train_help, experiment_help):
        assert "--epochs INT Epochs to train" in text and "--updates-per-episode FLOAT Learner updates" in text
        assert not [word for word in text.split() if word.startswith(("--switch.", "--rate.", "--rewards."))]
    assert "--method {dense,sparse,d2s,d2s-recompute,d2s-reset,d2sr} Method of the paper's table" in train_help
    assert "--resets INT Most network resets" in train_help and "--dense-reward STR Dense reward" in train_help
    planned = "Refused: the plan gives each run its own (see --dry-run)."
    for flag in ("--method {dense,sparse,d2s,d2s-recompute,d2s-reset,d2sr}", "--dense-reward STR", "--resets INT"):
        assert f"{flag} {planned}" in experiment_help
    assert f"--switch-trigger {{epoch,plateau,samples,command}} {planned}" in experiment_help
    assert "--switch-epoch INT Epoch after which" in experiment_help  # the rest of the group is d2sr train's


def test_a_flat_file_sets_nested_settings_and_writes_back_the_same(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('[common]\nmethod = "d2s"\n[learner]\nepochs = 7\nplateau_delta = 1\n[replay]\nseed_stream = 4\n')
    learner, replay = resolve(LearnerConfig, config_file=path), resolve(ReplayConfig, config_file=path)
    assert (learner.switch.epochs, learner.switch.plateau_delta, learner.rewards.method) == (7, 1.0, "d2s")
    assert (replay.streams.seed_stream, replay.rewards.method) == (4, "d2s")
    path.write_text("[learner]\nepochs = 'many'\n")
    with pytest.raises(ConfigError, match="epochs: expected an integer, got 'many'"):
        resolve(LearnerConfig, config_file=path)


@pytest.mark.skipif(not STORED, reason="no stored runs in docs/results")
@pytest.mark.parametrize("path", STORED, ids=lambda p: f"{p.parent.parent.name}/{p.parent.name}")
def test_a_stored_runs_config_yaml_loads_as_it_was_written(path: Path) -> None:
    """What `d2sr train --resume` reads (the file as --config) and `d2sr experiment` compares
    (each table with today's `to_dict`): every stored setting back as it was, read only."""
    data = read_file(path)
    for cls in (*SERVICES, TrainConfig):
        stored = section_of(data, cls.section, set(settings(cls)), str(path))
        stored = {k: v for k, v in stored.items() if k not in ("profile", "config")}
        written = to_dict(resolve(cls, profile="paper", config_file=path))
        assert {k: written[k] for k in stored} == stored, cls.__name__
    train = dataclasses.replace(resolve(TrainConfig, profile="paper", config_file=path), branch_from=None)
    services = service_configs(train, resuming=False, check=lambda s: None)
    assert services.learner.switch == group_of(train, SwitchSettings)
    assert services.replay.rewards == group_of(train, MethodSettings)
