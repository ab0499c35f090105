"""Runs you can trust: a killed `d2sr train` takes its services with it and a resume trains
alone; one learner and one replay a run; random streams that no two runs or starts share; what
made each start, recorded; an earlier version's config.yaml read as today's."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from support.bus import control, replay_stats
from support.processes import REPO, SMALL_RUN, ServiceProcess, proc_stats, run_d2sr, wait_until

from d2sr.actor.worker import worker_streams
from d2sr.core import atomic_file
from d2sr.core import run_dir as run_files
from d2sr.core.codec import parse
from d2sr.core.config import ActorConfig, ConfigError
from d2sr.core.episode_log import CONFIG_METADATA, PROVENANCE_METADATA, read_episodes, read_metadata
from d2sr.core.seeding import Purpose, stream
from d2sr.v1.episode_pb2 import Episode

BIN = Path(sys.executable).parent
PREFIX_S0 = REPO / "docs" / "results" / "baselines" / "prefix-s0"


def descendants(pid: int) -> set[int]:
    """`pid`'s live processes below it, from /proc (the services, the actor's forkserver and workers)."""
    stats = proc_stats()
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {p for p, fields in stats.items() if int(fields[1]) in frontier} - found
        found |= frontier
    return found


def metrics_epochs(run_dir: Path) -> list[int]:
    try:
        with open(run_dir / "metrics.csv", newline="") as f:
            return [int(r["epoch"]) for r in csv.DictReader(f)]
    except FileNotFoundError:
        return []


def episode_seeds(run_dir: Path) -> list[int]:
    return [parse(Episode, e.data).seed for log in run_files.episode_logs(run_dir) for e in read_episodes(log)]


# --- a killed train, and its resumes ------------------------------------------------------------


@pytest.mark.slow
def test_a_killed_train_takes_its_services_and_a_resume_trains_alone(tmp_path: Path) -> None:
    settings = tmp_path / "small.toml"
    settings.write_text(SMALL_RUN)
    run_dir = tmp_path / "reach"
    first = ["--env", "FetchReach-v4", "--profile", "cpu", "--actors", "2", "--no-multicast", "--epochs", "6",
             "--switch-epoch", "3", "--config", str(settings), "--run", "reach", "--runs-dir", str(tmp_path)]  # fmt: skip
    resume = ["--resume", str(run_dir)]  # its config.yaml keeps multicast off

    def start(args: list[str]) -> subprocess.Popen:
        out = open(tmp_path / "train.out", "ab")  # noqa: SIM115 - handed to the child
        try:
            return subprocess.Popen(
                [str(BIN / "d2sr"), "train", *args], stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        finally:
            out.close()

    for args in (first, resume):  # kill -9 mid-run, twice
        done = len(metrics_epochs(run_dir))
        train = start(args)
        wait_until(lambda: len(metrics_epochs(run_dir)) > done, 180, "an epoch of the run")  # noqa: B023
        tree = descendants(train.pid)
        assert len(tree) >= 5, f"replay, learner, actor, its forkserver and workers: {tree}"
        os.killpg(train.pid, signal.SIGKILL)  # the whole `d2sr train` group: its services have their own
        train.wait()
        # Orphans stop within PARENT_POLL_S + ORPHAN_GRACE_S (~5.5 s) by design, later when loaded: 30 s.
        wait_until(lambda: not (tree & set(proc_stats())), 30, "every process of the run to stop")  # noqa: B023

    train = start(resume)
    assert train.wait(240) == 0, (tmp_path / "train.out").read_text()[-3000:]
    assert metrics_epochs(run_dir) == [1, 2, 3, 4, 5, 6]  # each epoch once: one learner at a time

    # Three starts, three streams: no episode of one start repeats one of another.
    seeds = episode_seeds(run_dir)
    assert len(seeds) >= 6 * 4 and len(set(seeds)) == len(seeds)
    starts = run_files.starts(run_dir)
    assert [s["start"] for s in starts] == [0, 1, 2] and [s["resumed"] for s in starts] == [False, True, True]
    config = run_files.read_config(run_dir)
    assert config["actor"]["start"] == config["replay"]["start"] == 2
    logged = sorted(read_metadata(log)[PROVENANCE_METADATA]["start"] for log in run_files.episode_logs(run_dir))
    assert logged == ["0", "1", "2"]
    # Each log also holds the settings it was written under: the replay's and the run's of that start.
    for log in run_files.episode_logs(run_dir):
        settings = read_metadata(log)[CONFIG_METADATA]
        replay, run_config = yaml.safe_load(settings["replay"]), yaml.safe_load(settings["config.yaml"])
        assert replay["start"] == run_config["replay"]["start"] == int(read_metadata(log)[PROVENANCE_METADATA]["start"])
        assert run_config["train"]["env"] == "FetchReach-v4" and replay["run"] == run_config["replay"]["run"]


# --- one learner and one replay a run ---------------------------------------------------------


@pytest.mark.slow
def test_a_second_learner_or_replay_of_a_live_run_refuses_and_the_first_goes_on(
    service: Callable[..., ServiceProcess], hub: zenoh.Session, connect_args: list[str], run_name: str, tmp_path: Path
) -> None:
    replay_args = ("d2sr.replay.main", "--run", run_name, "--env", "FetchReach-v4", *connect_args)
    replay = service(*replay_args)
    replay.wait_for_log("replay ready", 60)
    learner_args = ("d2sr.learner.main", "--run", run_name, "--env", "FetchReach-v4", "--profile", "cpu",
                    "--hidden-sizes", "32", "--batch-size", "64", *connect_args)  # fmt: skip
    first = service(*learner_args, "--out-dir", str(tmp_path / "first"))
    first.wait_for_log("learner ready", 90)

    second = service(*learner_args, "--out-dir", str(tmp_path / "second"))
    assert second.wait_or_kill(60) == 2, second.log()
    assert f"another learner of run {run_name!r} is alive" in second.log()
    assert f"pid{first.pid}" in second.log(), second.log()  # it names the process that holds the run
    assert not (tmp_path / "second").exists()  # refused before it touched anything

    other_replay = service(*replay_args)
    assert other_replay.wait_or_kill(60) == 3, other_replay.log()
    assert f"another replay of run {run_name!r} is alive" in other_replay.log()
    assert f"pid{replay.pid}" in other_replay.log()

    assert first.alive() and replay.alive()
    assert control(hub, run_name, "status").ok
    assert replay_stats(hub, run_name).method == "d2sr"
    assert "another" not in first.log() + replay.log()


# --- the parent watch ----------------------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import sys, threading
    from d2sr.core.shutdown import stop_on_signals, stop_with_parent
    stop = threading.Event()
    stop_on_signals(stop)
    watched = stop_with_parent(stop, parent_pid=int(sys.argv[1]) if len(sys.argv) > 1 else None)
    print("watching", watched, flush=True)
    stop.wait(120)
    print("stopped", flush=True)
    """
)


def _parent_of_child(tmp_path: Path, *, watch: str) -> tuple[subprocess.Popen, Path]:
    """A parent process that starts the child (its output in a file) and sleeps; `watch`: 'env'
    (the child finds the parent in $D2SR_PARENT_PID) or 'pid' (it is told the parent's pid)."""
    out = tmp_path / "child.out"
    parent_code = textwrap.dedent(
        f"""
        import os, subprocess, sys, time
        from d2sr.core.shutdown import child_env
        args = [sys.executable, "-c", {CHILD!r}] + ([str(os.getpid())] if {watch!r} == "pid" else [])
        env = child_env() if {watch!r} == "env" else dict(os.environ)
        with open({str(out)!r}, "wb") as f:
            subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        time.sleep(300)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "D2SR_PARENT_PID"}
    return subprocess.Popen([sys.executable, "-c", parent_code], env=env, start_new_session=True), out


@pytest.mark.parametrize("watch", ["env", "pid"])
def test_a_process_stops_within_seconds_when_its_parent_is_killed(tmp_path: Path, watch: str) -> None:
    parent, out = _parent_of_child(tmp_path, watch=watch)
    try:
        wait_until(lambda: out.is_file() and "watching" in out.read_text(), 30, "the child to start")
        child = next(iter(descendants(parent.pid)))
        assert f"watching {parent.pid}" in out.read_text()
        parent.kill()  # SIGKILL: no handler, no goodbye
        parent.wait()
        wait_until(lambda: child not in proc_stats(), 10, "the orphaned child to stop")
        assert "stopped" in out.read_text()  # in its own order, not killed
    finally:
        parent.kill()


def test_without_a_parent_to_watch_nothing_is_watched() -> None:
    import threading

    from d2sr.core.shutdown import stop_with_parent

    saved = os.environ.pop("D2SR_PARENT_PID", None)
    try:
        assert stop_with_parent(threading.Event()) is None  # started by hand, systemd or Slurm
    finally:
        if saved is not None:
            os.environ["D2SR_PARENT_PID"] = saved


# --- random streams ------------------------------------------------------------------------------


def _env_seeds(seed: int, slot: int, start: int = 0, restarts: int = 0, seed_stream: int = 0, n: int = 200) -> set[int]:
    cfg = ActorConfig.flat(env="FetchReach-v4", seed=seed, start=start, seed_stream=seed_stream)
    _, train_seeds, eval_seeds = worker_streams(cfg, slot, restarts)
    return {int(train_seeds.integers(2**31)) for _ in range(n)} | {int(eval_seeds.integers(2**31)) for _ in range(n)}


def test_neighbouring_seeds_and_slots_share_no_env_seed() -> None:
    # seed + slot made worker 1 of seed 0 worker 0 of seed 1.
    runs = {seed: _env_seeds(seed, 0) | _env_seeds(seed, 1) for seed in (0, 1, 2)}
    assert not runs[0] & runs[1] and not runs[1] & runs[2] and not runs[0] & runs[2]


def test_each_start_restart_and_branch_draws_its_own_stream() -> None:
    incarnations = {
        "fresh": _env_seeds(0, 0),
        "resumed": _env_seeds(0, 0, start=1),
        "resumed twice": _env_seeds(0, 0, start=2),
        "worker restarted": _env_seeds(0, 0, restarts=1),
        "branch at epoch 40": _env_seeds(0, 0, seed_stream=40),
        "resumed branch": _env_seeds(0, 0, start=1, seed_stream=40),
    }
    names = list(incarnations)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not incarnations[a] & incarnations[b], (a, b)
    assert _env_seeds(0, 1, start=1) == _env_seeds(0, 1, start=1)  # reproducible from the run's own settings


def test_streams_are_fixed_length_so_trailing_zeros_count() -> None:
    # SeedSequence pads short entropy with zeros: [5] and [5, 0] would be one stream.
    a = stream(Purpose.HER_SAMPLER, seed=5, start=0, seed_stream=0).generate_state(4)
    b = stream(Purpose.HER_SAMPLER, seed=0, start=5, seed_stream=0).generate_state(4)
    c = stream(Purpose.ACTOR_WORKER, seed=5, start=0, seed_stream=0).generate_state(4)
    assert len({tuple(a), tuple(b), tuple(c)}) == 3
    with pytest.raises(ValueError, match="must be >= 0"):
        stream(Purpose.HER_SAMPLER, seed=-1, start=0, seed_stream=0)


def test_the_replay_sampler_draws_a_new_stream_each_start() -> None:
    from d2sr.core.config import ReplayConfig
    from d2sr.replay.state_machine import ReplayStateMachine

    def draws(**streams: int) -> np.ndarray:
        return ReplayStateMachine(ReplayConfig.flat(env="FetchReach-v4", **streams)).sampler.rng.integers(2**62, size=8)

    assert not np.array_equal(draws(start=0), draws(start=1))
    assert not np.array_equal(draws(start=0), draws(seed_stream=40))
    assert np.array_equal(draws(start=1), draws(start=1))


# --- an earlier version's run ------------------------------------------------------------------


def test_an_old_config_is_migrated_to_updates_per_episode(tmp_path: Path) -> None:
    run = tmp_path / "prefix-s0"
    shutil.copytree(PREFIX_S0, run)
    raw = yaml.safe_load((run / "config.yaml").read_text())
    assert raw["replay"]["samples_per_insert"] == 102.4 and "updates_per_episode" not in raw["train"]
    config = run_files.read_config(run)
    # 102.4 sampled transitions per inserted one, at batch 256 and 50-step episodes: 20 updates an episode.
    assert config["replay"]["updates_per_episode"] == config["train"]["updates_per_episode"] == 20.0
    # Nor has the replay a batch size now: its limiter counts batches.
    assert not {"samples_per_insert", "batch_size"} & config["replay"].keys()
    assert run_files.next_start(run) == 0  # no starts recorded and no episode log copied

    raw["replay"]["samples_per_insert"] = "lots"
    (run / "config.yaml").write_text(yaml.safe_dump(raw))
    with pytest.raises(ValueError, match="samples_per_insert"):
        run_files.read_config(run)


def test_the_committed_prefix_is_kept_or_resumed_by_todays_baselines_plan(tmp_path: Path) -> None:
    root = tmp_path / "push"
    root.mkdir()
    shutil.copytree(PREFIX_S0, root / "prefix-s0")
    settings = tmp_path / "push.toml"
    settings.write_text("[train]\nupdates_per_episode = 20\n")
    out = run_d2sr("experiment", "baselines", "--root", str(root), "--seeds", "1", "--epochs", "80",
                   "--switch-epoch", "20", "--config", str(settings), "--profile", "cpu", "--env", "FetchPush-v4",
                   "--dry-run", timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert f"run={root / 'prefix-s0'} method=dense" in out.stdout


def test_a_replay_batch_size_goes_and_an_error_buffer_in_transitions_becomes_updates() -> None:
    from d2sr.core.config import migrate

    old = {"replay": {"batch_size": 256, "error_buffer": 51_456.0, "updates_per_episode": 40.0}}
    assert migrate(old, "config.yaml") == {"replay": {"error_buffer": 201.0, "updates_per_episode": 40.0}}
    assert migrate({"replay": {"batch_size": 256, "error_buffer": None}}, "c") == {"replay": {"error_buffer": None}}


def test_a_migration_that_cannot_be_made_names_the_setting() -> None:
    from d2sr.core.config import migrate

    with pytest.raises(ConfigError, match=r"replay\.samples_per_insert"):
        migrate({"replay": {"samples_per_insert": 100.0}}, "old.toml")  # no batch size, no env


def test_a_run_config_records_the_commit_and_versions_of_each_start(tmp_path: Path) -> None:
    from d2sr.core import provenance

    record = provenance.collect(start=0)
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert record["git_commit"] == head.stdout.strip() and isinstance(record["git_dirty"], bool)
    assert set(record["packages"]) >= {"torch", "mujoco", "gymnasium-robotics", "eclipse-zenoh", "numpy"}
    assert all(record["packages"][name] for name in ("torch", "mujoco", "numpy"))
    assert record["cores"] == os.cpu_count() and record["cpu"] and record["d2sr"]
    path = run_files.write_config(tmp_path, {"train": {"seed": 0}}, [record, {**record, "start": 1}])
    assert [s["start"] for s in run_files.starts(tmp_path)] == [0, 1] and run_files.next_start(tmp_path) == 2
    assert yaml.safe_load(path.read_text())["provenance"][1]["packages"]["torch"] == record["packages"]["torch"]
    assert provenance.commits([{"git_commit": "a" * 40}, {"git_commit": "a" * 40, "git_dirty": True}, {}]) == [
        "a" * 12,
        "a" * 12 + "+dirty",
        "unknown",
    ]
    assert time.strptime(record["started"], "%Y-%m-%dT%H:%M:%S%z")


def test_a_file_replaced_atomically_is_old_or_new_never_half_and_a_failed_write_leaves_nothing(
    tmp_path: Path,
) -> None:
    path = tmp_path / "evaluation.json"
    path.write_text("old")
    with pytest.raises(OSError, match="disk full"), atomic_file.replacing(path) as tmp:
        tmp.write_text("half of the n")
        assert path.read_text() == "old"  # a report reading meanwhile finds the old file
        raise OSError("disk full")
    assert path.read_text() == "old" and list(tmp_path.iterdir()) == [path]
    atomic_file.write_text(path, "new")
    with atomic_file.replacing(tmp_path / "policy.pt", fsync=True) as tmp:
        tmp.write_bytes(b"weights")
    assert path.read_text() == "new" and (tmp_path / "policy.pt").read_bytes() == b"weights"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evaluation.json", "policy.pt"]


def test_a_start_records_the_gpu_its_learner_trains_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """The learner's device names the GPU (GPU 0's name was recorded even for cuda:1, and for a
    CPU learner on a GPU machine); faked here, so it runs without one."""
    import torch

    from d2sr.core import provenance

    names = {0: "Card A", 1: "Card B"}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda index=0: names[index])
    assert provenance.collect(device="cuda:1", start=0)["gpu"] == "Card B"
    assert provenance.collect(device="cuda", start=0)["gpu"] == "Card A"
    cpu = provenance.collect(device="cpu", start=0)
    assert cpu["gpu"] is None and cpu["device"] == "cpu"
