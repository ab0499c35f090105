"""Service configs: paper defaults, the cpu profile, files, CLI overrides, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from d2sr.core import config, envs
from d2sr.core.config import (
    ActorConfig,
    ConfigError,
    LearnerConfig,
    ReplayConfig,
    parse_args,
    resolve,
)


def test_paper_defaults() -> None:
    learner = LearnerConfig()
    assert (learner.switch.epochs, learner.episodes_per_epoch, learner.switch.switch_epoch) == (300, 50, 150)
    assert learner.hidden_sizes == (256, 256, 256) and learner.batch_size == 2048
    assert (learner.gamma, learner.polyak, learner.actor_lr, learner.critic_lr) == (0.98, 0.95, 1e-3, 1e-3)
    assert (learner.policy_delay, learner.target_noise, learner.target_noise_clip) == (2, 0.2, 0.5)
    assert (learner.action_l2, learner.norm_eps, learner.norm_clip, learner.eval_episodes) == (1.0, 0.01, 5.0, 10)
    assert (learner.rewards.method, learner.rewards.dense_reward) == ("d2sr", "r3")
    actor = ActorConfig()
    assert (actor.action_noise, actor.random_eps, actor.env) == (0.2, 0.3, "FetchPush-v4")
    replay = ReplayConfig()
    assert replay.capacity == 1_000_000 and replay.her_k == 4
    assert replay.rate.updates_per_episode == 40.0 and not hasattr(replay, "batch_size")


def test_cpu_profile_changes_only_the_batch() -> None:
    paper, cpu = resolve(LearnerConfig, profile="paper"), resolve(LearnerConfig, profile="cpu")
    assert cpu.batch_size == 256
    assert {k: v for k, v in vars(cpu).items() if k not in ("batch_size", "profile")} == {
        k: v for k, v in vars(paper).items() if k not in ("batch_size", "profile")
    }
    assert vars(resolve(ReplayConfig, profile="cpu")) == {
        **vars(resolve(ReplayConfig, profile="paper")),
        "profile": "cpu",
    }


def test_batch_size_alone_keeps_the_updates_per_episode(tmp_path: Path) -> None:
    """`d2sr train --batch-size 512` must not change the paper's 40 updates per episode: the
    replay's limiter counts batches, whatever their size."""
    from d2sr.training.config import TrainConfig, service_configs

    toml = tmp_path / "b.toml"
    toml.write_text("[learner]\nbatch_size = 512\n")
    for cfg, batch, upe in (
        (parse_args(TrainConfig, ["--config", str(toml), "--profile", "cpu"], prog="t"), 512, 40.0),
        (parse_args(TrainConfig, ["--profile", "cpu", "--updates-per-episode", "20"], prog="t"), 256, 20.0),
    ):
        services = service_configs(cfg, resuming=False)
        assert services.learner.batch_size == batch
        assert services.replay.rate.updates_per_episode == upe


def test_every_command_defaults_to_the_profile_of_its_device() -> None:
    """One rule everywhere: `auto`, which is `paper` on a CUDA device and `cpu` otherwise. The
    replay needs none (its limiter counts batches), so services started apart pace alike."""
    from d2sr.experiments.config import ExperimentConfig
    from d2sr.training.config import TrainConfig

    commands = (ReplayConfig, ActorConfig, LearnerConfig, TrainConfig, ExperimentConfig)
    assert {cls.__name__: cls().profile for cls in commands} == {cls.__name__: "auto" for cls in commands}
    for cls in (ReplayConfig, ActorConfig, LearnerConfig):
        assert parse_args(cls, [], prog="t").profile == "cpu"  # this machine has no CUDA
    assert parse_args(LearnerConfig, [], prog="t").batch_size == 256


def test_auto_reads_the_device_the_config_file_gives(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`d2sr-learner --config gpu.toml` with the device in the file: `auto` is judged on that
    device, not on the flag's default."""
    seen: list[str] = []
    monkeypatch.setattr(config.command_line, "auto_profile", lambda device: seen.append(device) or "cpu")
    toml = tmp_path / "gpu.toml"
    toml.write_text('[learner]\ndevice = "cuda"\n')
    parse_args(LearnerConfig, ["--config", str(toml), "--device", "cpu"], prog="t")  # the flag wins
    with pytest.raises(SystemExit):  # no CUDA on this machine: refused, after the profile is chosen
        parse_args(LearnerConfig, ["--config", str(toml)], prog="t")
    assert seen == ["cpu", "cuda"]


def test_train_profile_follows_the_device() -> None:
    from d2sr.training.config import TrainConfig

    assert parse_args(TrainConfig, [], prog="t").profile == "cpu"
    assert parse_args(TrainConfig, ["--profile", "paper"], prog="t").profile == "paper"
    assert parse_args(TrainConfig, ["--profile", "auto"], prog="t").profile == "cpu"
    assert config.auto_profile("cuda") == "paper" and config.auto_profile("cpu") == "cpu"


def test_file_then_cli_precedence(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text(
        '[common]\nrun = "exp"\nenv = "FetchReach-v4"\n[learner]\nbatch_size = 64\nhidden_sizes = [32, 32]\n'
    )
    cfg = parse_args(LearnerConfig, ["--config", str(toml), "--batch-size", "128"], prog="t")
    assert (cfg.run, cfg.env, cfg.batch_size, cfg.hidden_sizes) == ("exp", "FetchReach-v4", 128, (32, 32))
    replay = parse_args(ReplayConfig, ["--config", str(toml)], prog="t")
    assert replay.run == "exp" and replay.env == "FetchReach-v4"
    yaml_file = tmp_path / "actor.yaml"
    yaml_file.write_text("n: 3\nobs_noise: 0.01\n")
    actor = parse_args(ActorConfig, ["--config", str(yaml_file), "--profile", "cpu"], prog="t")
    assert (actor.n, actor.obs_noise, actor.profile) == (3, 0.01, "cpu")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[learner]\nbatch_sise = 3\n", "unknown learner setting 'batch_sise'"),
        ("[lerner]\nbatch_size = 3\n", "unknown table"),
        ("[learner]\nbatch_size = 'big'\n", "batch_size: expected an integer"),
        ("[learner]\nmethod = 'd3sr'\n", "'d3sr' is not one of"),
        ("[learner]\nbatch_size = = 3\n", "run.toml"),
    ],
)
def test_bad_file_settings_are_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        resolve(LearnerConfig, config_file=path)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env", "FetchStack-v4"], "unknown env 'FetchStack-v4'; supported: FetchReach-v4"),
        (["--dense-reward", "r9"], "unknown reward 'r9'; one of: r1, r2, r3, r4, sparse, or a plug-in"),
        (["--dense-reward", "sparse"], "dense_reward 'sparse' is the sparse reward"),
        (["--dense-reward", "no_such_module:shaped"], "module 'no_such_module' does not import"),
        (["--run", "a/b"], "invalid run name"),
        (["--batch-size", "0"], "batch_size must be > 0"),
        (["--gamma", "1.5"], "gamma must be in"),
        (["--config", "/nonexistent.toml"], "config file not found"),
        (["--connect", "localhost"], "invalid Zenoh endpoint"),
        (
            ["--plateau-epochs", "10", "--reset-plateau-epochs", "5"],
            "reset_plateau_epochs must be 0 (as plateau_epochs) or >= plateau_epochs (10), got 5",
        ),
        (
            ["--switch-trigger", "samples", "--switch-epoch", "5", "--min-switch-epoch", "20"],
            "min_switch_epoch (20) must not exceed switch_epoch (5), the samples trigger's backstop",
        ),
    ],
)
def test_bad_cli_arguments_exit_2_with_a_message(argv: list[str], message: str, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse_args(LearnerConfig, argv, prog="d2sr-learner")
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_actor_ids_are_stable_per_slot() -> None:
    cfg = ActorConfig(id_prefix="hostc")
    assert [cfg.actor_id(i) for i in range(2)] == ["hostc-0", "hostc-1"]
    with pytest.raises(ConfigError, match="random_eps"):
        ActorConfig(random_eps=1.5).validate()


def test_booleans_read_as_one_flag_each_whatever_a_file_set(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A setting's flag pair does not depend on its default: a file that turned multicast off
    (a resumed run's config.yaml) still takes --no-multicast, and --multicast turns it back on."""
    off = tmp_path / "off.toml"
    off.write_text("[learner]\nmulticast = false\n")
    assert parse_args(LearnerConfig, ["--config", str(off), "--no-multicast"], prog="t").multicast is False
    assert parse_args(LearnerConfig, ["--config", str(off), "--multicast"], prog="t").multicast is True
    assert parse_args(LearnerConfig, ["--no-multicast"], prog="t").multicast is False
    with pytest.raises(SystemExit):
        parse_args(LearnerConfig, ["--no-no-multicast"], prog="t")
    assert "Unrecognized options: --no-no-multicast" in capsys.readouterr().err


def test_an_earlier_no_multicast_setting_is_read_as_multicast(tmp_path: Path) -> None:
    old = tmp_path / "config.yaml"
    old.write_text("common:\n  no_multicast: true\nlearner:\n  no_multicast: false\nactor:\n  n: 1\n")
    assert resolve(LearnerConfig, config_file=old).multicast is True  # its own table over common
    assert resolve(ActorConfig, config_file=old).multicast is False
    flat = tmp_path / "flat.yaml"
    flat.write_text("no_multicast: true\n")
    assert resolve(ActorConfig, config_file=flat).multicast is False


EXAMPLE_TASK = Path(__file__).resolve().parent.parent / "examples" / "own-task" / "src"


def test_an_env_spec_plugin_makes_its_env_the_runs_and_a_contradicting_env_is_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLE_TASK))
    monkeypatch.setattr("d2sr.core.envs.ENVS", dict(envs.ENVS))
    monkeypatch.setattr("d2sr.core.plugins.ENVS", envs.ENVS)
    learner = config.parse_args(LearnerConfig, ["--env-spec", "d2sr_pointmass:SPEC"], prog="t")
    assert learner.env == "PointMassReach-v0" and envs.env_spec("PointMassReach-v0").obs_dim == 6
    same = config.parse_args(
        LearnerConfig, ["--env-spec", "d2sr_pointmass:SPEC", "--env", "PointMassReach-v0"], prog="t"
    )
    assert same.env == "PointMassReach-v0"
    with pytest.raises(ConfigError, match=r"--env FetchReach-v4 is not the env of --env-spec d2sr_pointmass:SPEC"):
        LearnerConfig(env="FetchReach-v4", env_spec="d2sr_pointmass:SPEC").validate()
    with pytest.raises(ConfigError, match="--env-spec 'd2sr_pointmass:NOPE': module 'd2sr_pointmass' has no 'NOPE'"):
        LearnerConfig(env_spec="d2sr_pointmass:NOPE").validate()
