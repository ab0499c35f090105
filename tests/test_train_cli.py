"""`d2sr train` end to end on FetchReach-v4 (cpu profile, tiny epochs), its run directory,
a resume, and the MCAP tools on the log it wrote."""

from __future__ import annotations

import csv
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml
import zenoh
from support.processes import SMALL_RUN as SMALL
from support.processes import ServiceProcess, free_port, run_d2sr, wait_until

from d2sr.core import codec
from d2sr.core.episode_log import read_episodes
from d2sr.core.keys import Keys
from d2sr.core.transport import TransportError, query_one
from d2sr.v1.replay_pb2 import ReplayStats


def train(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return run_d2sr("train", *args, timeout=timeout)


def rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short run: 3 epochs, switching at epoch 2, two settings --set, then resumed to 5 epochs."""
    root = tmp_path_factory.mktemp("train")
    settings = root / "small.toml"
    settings.write_text(SMALL)
    hub = f"tcp/127.0.0.1:{free_port()}"
    common = ["--env", "FetchReach-v4", "--profile", "cpu", "--actors", "1", "--no-multicast", "--hub", hub]
    first = train(*common, "--config", str(settings), "--run", "reach", "--runs-dir", str(root), "--epochs", "3",
                  "--switch-epoch", "2", "--set", "replay.her_k=2", "learner.hidden_sizes=[48,48]")  # fmt: skip
    run_dir = root / "reach"
    assert first.returncode == 0, first.stdout + first.stderr + _logs(run_dir)
    assert "done: 3 epochs" in first.stdout
    assert len(rows(run_dir)) == 3
    second = train("--resume", str(run_dir), "--epochs", "5", "--hub", hub)
    assert second.returncode == 0, second.stdout + second.stderr + _logs(run_dir)
    return run_dir


def _logs(run_dir: Path) -> str:
    return "".join(f"\n--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((run_dir / "logs").glob("*.log")))


@pytest.mark.slow
def test_run_directory_holds_everything(trained: Path) -> None:
    metrics = rows(trained)
    assert [int(r["epoch"]) for r in metrics] == [1, 2, 3, 4, 5]
    assert [r["switched"] for r in metrics] == ["0", "0", "1", "1", "1"]
    steps = [int(r["env_steps"]) for r in metrics]
    assert steps == sorted(steps) and steps[-1] >= 5 * 4 * 50
    config = yaml.safe_load((trained / "config.yaml").read_text())
    assert config["train"]["env"] == "FetchReach-v4" and config["learner"]["batch_size"] == 64
    assert config["replay"]["method"] == config["learner"]["method"] == "d2sr"
    # --set values over the file's (hidden_sizes [64, 64]), resolved and kept by the resume
    assert (config["replay"]["her_k"], config["learner"]["hidden_sizes"]) == (2, [48, 48])
    assert config["train"]["overrides"] == ["replay.her_k=2", "learner.hidden_sizes=[48,48]"]
    assert (trained / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (trained / "checkpoint.pt").stat().st_size > 0
    assert any((trained / "tb").iterdir())
    logs = sorted(trained.glob("episodes*.mcap"))
    assert len(logs) == 2, logs  # the resumed replay never overwrites the first log
    episodes = [e for log in logs for e in read_episodes(log)]
    assert len(episodes) >= 5 * 4


@pytest.mark.slow
def test_an_existing_run_is_never_overwritten(trained: Path) -> None:
    result = train("--run", trained.name, "--runs-dir", str(trained.parent), "--env", "FetchReach-v4")
    assert result.returncode == 2 and "--resume" in result.stderr
    assert len(rows(trained)) == 5


@pytest.mark.slow
def test_inspect_and_replay_log_into_a_fresh_replay(
    trained: Path, service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str
) -> None:
    log = sorted(trained.glob("episodes*.mcap"))[0]
    count = sum(1 for _ in read_episodes(log))
    summary = run_d2sr("inspect", str(log), timeout=60)
    assert summary.returncode == 0, summary.stderr
    assert f"{count:,} episodes, {count * 50:,} steps" in summary.stdout
    assert "FetchReach-v4" in summary.stdout and "success rate" in summary.stdout

    replay = service("d2sr.replay.main", "--run", run_name, "--env", "FetchReach-v4", *connect_args)
    replay.wait_for_log("replay ready", 60)
    sent = run_d2sr("replay-log", str(log), "--run", run_name, "--fast", *connect_args, timeout=120)
    assert sent.returncode == 0, sent.stderr
    assert f"sent {count:,} episodes" in sent.stdout

    def inserted() -> int:
        try:
            return codec.parse(ReplayStats, query_one(hub, Keys(run_name).replay_stats, None, 2.0)).inserted_episodes
        except TransportError:
            return 0

    wait_until(lambda: inserted() == count, 20, f"the fresh replay to hold all {count} episodes")


def test_a_resumed_branch_keeps_its_prefix_whatever_settings_file_it_reads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from d2sr.core.config import parse_args
    from d2sr.training.config import TrainConfig

    def run_dir(name: str, branch_from: Path | None) -> Path:
        d = tmp_path / name
        d.mkdir()
        train = {
            "env": "FetchReach-v4",
            "method": "d2sr",
            "seed": 0,
            "branch_from": str(branch_from) if branch_from else None,
        }
        (d / "config.yaml").write_text(yaml.safe_dump({"train": train}))
        (d / "checkpoint.pt").write_bytes(b"")
        (d / "episodes.mcap").write_bytes(b"")
        return d

    prefix, other = run_dir("prefix-s0", None), run_dir("other-s0", None)
    branch, scratch = run_dir("d2sr-s0", prefix), run_dir("sparse-s0", None)
    plan = tmp_path / "plan.yaml"  # an experiment's settings file for the run: it names no prefix
    plan.write_text(yaml.safe_dump({"train": {"env": "FetchReach-v4", "method": "d2sr", "seed": 0}}))

    def parse(*args: str) -> TrainConfig:
        return parse_args(TrainConfig, ["--config", str(plan), *args], prog="d2sr train")

    # Its replay must reload the prefix's episodes, so the resume goes on from it.
    assert parse("--resume", str(branch)).branch_from == prefix
    assert parse("--resume", str(branch), "--branch-from", str(prefix)).branch_from == prefix
    assert parse("--resume", str(scratch)).branch_from is None
    for resumed, given, says in ((branch, other, f"branched from {prefix}"), (scratch, prefix, "trained from scratch")):
        with pytest.raises(SystemExit) as exit_:
            parse("--resume", str(resumed), "--branch-from", str(given))
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        assert says in err and f"cannot go on from --branch-from {given}" in err, err
