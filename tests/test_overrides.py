"""Every setting from the command line: `--set TABLE.KEY=VALUE` overrides (typed, validated,
between the config file and the flags) for `d2sr train` and `d2sr experiment`, and `--sweep`
grids crossed with an experiment's plan."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from support.processes import run_d2sr as d2sr
from support.processes import tiny_experiment_args as tiny_args

from d2sr.analysis.results import collect
from d2sr.core.config import ConfigError, LearnerConfig, ReplayConfig, parse_args, parse_overrides
from d2sr.experiments import ExperimentConfig, plan
from d2sr.experiments.reuse import planned_settings
from d2sr.training.config import TrainConfig, service_configs

CLASSES = {"train": TrainConfig, "replay": ReplayConfig, "learner": LearnerConfig}
FIXTURES = Path(__file__).parent / "fixtures" / "comparison"


def test_values_are_read_as_their_settings_types() -> None:
    tables = parse_overrides(
        [
            "learner.batch_size=512",
            "learner.critic_lr=1e-4",  # YAML would read this as a string
            "learner.hidden_sizes=[64, 64]",
            "learner.torch_threads=null",
            "learner.device=cuda:1",
            "replay.rate_limit=false",
            "replay.error_buffer=2000",
            "replay.record=logs/x.mcap",
            "train.updates-per-episode=20",
        ],
        CLASSES,
    )
    learner, replay = tables["learner"], tables["replay"]
    assert (learner["batch_size"], learner["critic_lr"], learner["hidden_sizes"]) == (512, 1e-4, (64, 64))
    assert (learner["torch_threads"], learner["device"]) == (None, "cuda:1")
    assert (
        replay["rate_limit"] is False and replay["error_buffer"] == 2000.0 and replay["record"] == Path("logs/x.mcap")
    )
    assert tables["train"] == {"updates_per_episode": 20.0}
    assert parse_overrides(["learner.hidden_sizes=128,128"], CLASSES)["learner"]["hidden_sizes"] == (128, 128)


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("learner.batch_size", "expected TABLE.KEY=VALUE"),
        ("batch_size=512", "expected TABLE.KEY=VALUE"),
        ("lerner.batch_size=512", "unknown table 'lerner'; expected one of ['train', 'replay', 'learner']"),
        ("learner.batch_sise=512", "unknown learner setting 'batch_sise'; known: action_l2, actor_lr"),
        ("learner.batch_size=big", "--set learner.batch_size: expected an integer, got 'big'"),
        ("learner.gamma=high", "--set learner.gamma: expected a number, got 'high'"),
        ("learner.method=d3sr", "--set learner.method: 'd3sr' is not one of"),
        ("replay.rate_limit=maybe", "--set replay.rate_limit: expected true or false, got 'maybe'"),
        ("train.profile=paper", "unknown train setting 'profile'"),  # read before the overrides
        ("train.overrides=x", "unknown train setting 'overrides'"),
    ],
)
def test_a_bad_override_names_itself(item: str, message: str) -> None:
    with pytest.raises(ConfigError, match=None) as error:
        parse_overrides([item], CLASSES)
    assert message in str(error.value)


def test_an_override_is_given_once() -> None:
    with pytest.raises(ConfigError, match=r"replay.her_k is given twice"):
        parse_overrides(["replay.her_k=8", "replay.her_k=2"], CLASSES)


def test_precedence_file_then_overrides_then_flags(tmp_path: Path) -> None:
    settings = tmp_path / "run.toml"
    settings.write_text("[train]\nepochs = 30\nswitch_epoch = 10\n[learner]\npolyak = 0.9\ngamma = 0.97\n")
    argv = ["--config", str(settings), "--set", "train.epochs=20", "learner.polyak=0.99", "replay.her_k=8"]
    cfg = parse_args(TrainConfig, [*argv, "--epochs", "12", "--runs-dir", str(tmp_path)], prog="t")
    assert cfg.switch.epochs == 12  # the flag over the override over the file
    assert cfg.overrides == ("train.epochs=20", "learner.polyak=0.99", "replay.her_k=8")
    services = service_configs(cfg, resuming=False)
    assert (services.learner.polyak, services.learner.gamma, services.learner.switch.epochs) == (0.99, 0.97, 12)
    assert services.replay.her_k == 8 and services.learner.batch_size == 256
    assert parse_args(TrainConfig, argv, prog="t").switch.epochs == 20


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["learner.epochs=3"], "--set learner.epochs: d2sr train gives it; use --epochs"),
        (["actor.n=4"], "--set actor.n: d2sr train gives it; use --actors"),
        (["replay.reward_noise=0.1"], "--set replay.reward_noise: d2sr train gives it; use --noise"),
        (["replay.batch_size=64"], "unknown replay setting 'batch_size'"),  # the limiter counts batches
        (["learner.out_dir=elsewhere"], "--set learner.out_dir: d2sr train gives it; it comes from the run"),
        (["learner.gamma=2"], "learner: gamma must be in (0, 1), got 2.0"),  # a valid type, a bad value
        (["learner.hidden_sizes=[]"], "learner: hidden_sizes must be positive widths"),
        (["learner.device=cuda:7"], "--set learner.device: d2sr train gives it; use --device"),
        (["learner.norm_clip=0"], "learner: norm_clip must be > 0, got 0.0"),
    ],
)
def test_d2sr_train_refuses_a_lost_or_bad_override_before_anything_starts(
    tmp_path: Path, items: list[str], message: str
) -> None:
    out = d2sr("train", "--env", "FetchReach-v4", "--runs-dir", str(tmp_path), "--run", "r", "--set", *items)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert not (tmp_path / "r").exists()


def experiment(argv: list[str]) -> ExperimentConfig:
    return parse_args(ExperimentConfig, argv, prog="t")


def test_a_sweep_crosses_the_plan_and_names_its_runs(tmp_path: Path) -> None:
    argv = ["baselines", "--seeds", "2", "--runs-dir", str(tmp_path), "--set", "replay.her_k=8"]
    cfg = experiment([*argv, "--sweep", "learner.polyak=0.95,0.99", "--sweep", "learner.hidden_sizes=[64,64],[128]"])
    runs = plan(cfg)
    assert len(runs) == 4 * len(plan(experiment(argv)))  # 2 x 2 grid points, each the whole plan
    names = {run.name for run in runs}
    assert {"prefix-polyak0.95-hidden_sizes64x64-s0", "d2sr-polyak0.99-hidden_sizes128-s1"} <= names
    branch = next(r for r in runs if r.name == "d2s-polyak0.99-hidden_sizes64x64-s1")
    assert branch.branch_from == "prefix-polyak0.99-hidden_sizes64x64-s1"  # each point its own prefix
    assert branch.settings == ("learner.polyak=0.99", "learner.hidden_sizes=[64,64]")
    settings = planned_settings(cfg, branch)  # the run's file: its point over --set
    assert settings["learner"] == {"polyak": 0.99, "hidden_sizes": [64, 64]} and settings["replay"] == {"her_k": 8}
    assert "overrides" not in settings["train"]
    # A swept train setting goes into the run's train table.
    cfg = experiment([*argv, "--sweep", "train.updates_per_episode=20,40"])
    run = plan(cfg)[-1]
    assert run.name == "d2sr-updates_per_episode40-s1"
    assert planned_settings(cfg, run)["train"]["updates_per_episode"] == 40.0


def test_dry_run_lists_the_grid_and_each_runs_point(tmp_path: Path) -> None:
    out = d2sr("experiment", "baselines", "--seeds", "1", "--runs-dir", str(tmp_path), "--dry-run",
               "--sweep", "learner.polyak=0.95,0.99", "--sweep", "replay.her_k=4,8")  # fmt: skip
    assert out.returncode == 0, out.stderr
    settings, *lines = out.stdout.splitlines()
    assert settings.startswith("# baselines on FetchPush-v4")  # what the runs train with, then the grid
    assert lines[0] == "grid: learner.polyak=0.95,0.99 x replay.her_k=4,8: 4 points"
    assert len(lines) == 1 + 4 * 5
    assert lines[1].endswith("epochs=150 set=learner.polyak=0.95,replay.her_k=4")
    assert not (tmp_path / "baselines").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sweep", "learner.polyak"], "--sweep 'learner.polyak': expected TABLE.KEY=V1,V2,..."),
        (["--sweep", "learner.polyak=0.9,0.9"], "a value is given twice"),
        (["--sweep", "learner.polyak=0.9", "--sweep", "learner.polyak=0.8"], "learner.polyak is swept twice"),
        (["--sweep", "learner.polyak=0.9", "--set", "learner.polyak=0.5"], "learner.polyak is also --set"),
        (["--sweep", "learner.polyak=0.9,1.5"], "learner: polyak must be in [0, 1), got 1.5"),
        (["--sweep", "learner.polyak=0.9,high"], "--sweep learner.polyak: expected a number, got 'high'"),
        (["--sweep", "learner.epochs=10,20"], "--sweep learner.epochs: d2sr train gives it; use --epochs"),
        (["--sweep", "learner.nope=1,2"], "--sweep 'learner.nope=1': unknown learner setting 'nope'"),
        (["--sweep", "learner.polyak=0.9", "--set", "learner.epochs=3"], "--set learner.epochs: d2sr train gives it"),
        (["--sweep", "train.switch_epoch=10,20"], "the plan itself sets switch_epoch"),
        (["--method", "d2s"], "--method d2s: the experiment gives each run its method from its plan"),
        (["--run", "mine"], "--run mine: the experiment names each run"),
        (["--set", "train.dense_reward=r1"], "--dense-reward r1: the experiment gives each run its dense_reward"),
    ],
)
def test_an_experiment_refuses_a_bad_sweep_and_the_settings_it_plans(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = d2sr("experiment", "baselines", "--runs-dir", str(tmp_path), "--dry-run", *args)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert not (tmp_path / "baselines").exists()


def test_an_existing_run_of_another_point_is_a_reuse_conflict(tmp_path: Path) -> None:
    """A kept run is compared with its grid point: the sweep's values are its planned settings."""
    base = ["ablation", "--seeds", "1", *tiny_args(tmp_path)]
    root = tmp_path / "ablation"
    (root / "d2sr-her_k8-s0").mkdir(parents=True)
    stored = {"train": {"method": "d2sr"}, "replay": {"her_k": 2}, "learner": {}, "actor": {}}
    (root / "d2sr-her_k8-s0" / "config.yaml").write_text(yaml.safe_dump(stored))
    out = d2sr("experiment", *base, "--sweep", "replay.her_k=8", "--dry-run")
    assert out.returncode == 2 and "replay.her_k: has 2, planned 8" in out.stderr, out.stderr


def test_report_groups_a_sweeps_runs_by_their_swept_values(tmp_path: Path) -> None:
    for source, target in (("d2sr-s0", "d2sr-polyak0.95-s0"), ("d2sr-s1", "d2sr-polyak0.95-s1"),
                           ("d2sr-s2", "d2sr-polyak0.99-s2"), ("sparse-s0", "sparse-polyak0.95-s0")):  # fmt: skip
        shutil.copytree(FIXTURES / source, tmp_path / target)
    variants = collect(tmp_path).variants
    assert {label: sorted(r.name for r in runs) for label, runs in variants.items()} == {
        "d2sr-polyak0.95": ["d2sr-polyak0.95-s0", "d2sr-polyak0.95-s1"],
        "d2sr-polyak0.99": ["d2sr-polyak0.99-s2"],
        "sparse-polyak0.95": ["sparse-polyak0.95-s0"],
    }
