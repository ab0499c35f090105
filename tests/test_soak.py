"""The chaos soak (`make soak`; marked `soak`, so not in `make test`): two FetchReach runs of
`d2sr train` with the same settings side by side, one of them killed with SIGKILL every 60-120 s
(a seeded random choice of an actor worker, the actor service, the replay, the learner), the
other left alone. Both must end by themselves with exit status 0.

Reported (printed, and written as JSON to $D2SR_SOAK_OUT when set): kills survived, the time to
recover from each (the killed part running again and the learner's updates and the replay's
inserted episodes both growing past where they were), episodes published but never stored,
epochs and env seeds repeated, the updates per episode over the run and the final test success
of both runs. docs/reliability.md holds the figures of a run.

Settings: D2SR_SOAK_EPOCHS (default 24: about 20 minutes on 2 loaded cores), D2SR_SOAK_SEED.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import descendants, free_port

from d2sr.core import checkpoint, codec
from d2sr.core import run_dir as run_files
from d2sr.core.config import ServiceConfig
from d2sr.core.episode_log import read_episodes
from d2sr.core.keys import Keys
from d2sr.core.transport import TransportError, open_session, query_one, subscribe
from d2sr.replay.rate_limiter import default_error_buffer
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ActorStatus, ControlReply, ControlRequest
from d2sr.v1.replay_pb2 import ReplayStats

pytestmark = [pytest.mark.soak, pytest.mark.timeout(3 * 3600)]  # two runs of ~20 min, not the suite's 600 s

BIN = Path(sys.executable).parent
EPOCHS = int(os.environ.get("D2SR_SOAK_EPOCHS", "24"))
SEED = int(os.environ.get("D2SR_SOAK_SEED", "0"))
KILL_EVERY_S = (60.0, 120.0)
TARGETS = ("actor worker", "actor", "replay", "learner")
RECOVERY_LIMIT_S = 300.0
EPISODES_PER_EPOCH = 25
UPDATES_PER_EPISODE = 40.0
SETTINGS = f"""
[learner]
episodes_per_epoch = {EPISODES_PER_EPOCH}
eval_episodes = 10
[train]
updates_per_episode = {UPDATES_PER_EPISODE}
"""
"""FetchReach with the cpu profile's batch and networks, epochs of 25 episodes."""


@dataclass
class Kill:
    at_s: float
    """Seconds into the soak."""
    target: str
    pid: int
    recovered_s: float | None = None
    """Seconds until the run was whole again (None: it was not within RECOVERY_LIMIT_S)."""


@dataclass
class Figures:
    kills: list[Kill] = field(default_factory=list)
    published: int = 0
    stored: int = 0
    published_not_stored: int = 0
    stored_twice: int = 0
    epochs_repeated: int = 0
    epochs_missing: int = 0
    seeds_repeated: int = 0
    service_restarts: int = 0
    updates_per_episode: float = float("nan")
    final_test_success: float = float("nan")
    calm_final_test_success: float = float("nan")
    calm_updates_per_episode: float = float("nan")
    wall_min: float = float("nan")
    calm_wall_min: float = float("nan")


class Watch:
    """A session on the killed run's hub: every episode published, and the run's vital counts."""

    def __init__(self, hub: str, run: str) -> None:
        self.keys = Keys(run)
        self.session = open_session(ServiceConfig(connect=(hub,), multicast=False))
        self.published: set[tuple[str, int]] = set()
        """(actor id, env seed) of each: an episode's index starts again with each actor start."""
        self._lock = threading.Lock()
        self._sub = subscribe(self.session, self.keys.all_episodes, self._on_episode)

    def _on_episode(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(codec.CodecError):
            ep = codec.parse(Episode, sample.payload.to_bytes())
            with self._lock:
                self.published.add((ep.actor_id, ep.seed))

    def counts(self) -> tuple[int, int] | None:
        """(learner updates, replay inserted episodes), None while either does not answer."""
        try:
            request = ControlRequest(command="status").SerializeToString()
            updates = codec.parse(
                ControlReply, query_one(self.session, self.keys.control, request, timeout_s=2)
            ).updates
            inserted = codec.parse(ReplayStats, query_one(self.session, self.keys.replay_stats, timeout_s=2))
        except (TransportError, codec.CodecError):
            return None
        return int(updates), int(inserted.inserted_episodes)

    def worker_pids(self) -> list[int]:
        pids = []
        for reply in self.session.get(self.keys.all_actor_status, timeout=2.0):
            if reply.ok is not None:
                with contextlib.suppress(codec.CodecError):
                    pids.append(int(codec.parse(ActorStatus, reply.ok.payload.to_bytes()).pid))
        return [p for p in pids if p > 0]

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def service_pid(train_pid: int, service: str) -> int | None:
    for pid in descendants(train_pid):
        with contextlib.suppress(OSError):
            if f"d2sr.{service}.main".encode() in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"):
                return pid
    return None


def train(tmp_path: Path, run: str, hub: str) -> subprocess.Popen:
    settings = tmp_path / "soak.toml"
    settings.write_text(SETTINGS)
    argv = [str(BIN / "d2sr"), "train", "--env", "FetchReach-v4", "--profile", "cpu", "--actors", "2",
            "--no-multicast", "--hub", hub, "--config", str(settings), "--run", run, "--runs-dir", str(tmp_path),
            "--epochs", str(EPOCHS), "--switch-epoch", "5", "--seed", "0", "--restart-budget", "30"]  # fmt: skip
    log = open(tmp_path / f"{run}.out", "w")  # noqa: SIM115 - the child's
    return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, text=True)


def rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / run_files.METRICS_FILE, newline="") as f:
        return list(csv.DictReader(f))


def pick_victim(target: str, train_pid: int, watch: Watch) -> int | None:
    if target == "actor worker":
        pids = watch.worker_pids()
        return pids[0] if pids else None
    return service_pid(train_pid, target)


def wait_recovered(target: str, old_pid: int, train_pid: int, watch: Watch, since: float) -> float | None:
    """Seconds from `since` until the killed part is replaced and the run moves again: the
    learner's updates and the replay's inserted episodes both grow past their first values
    read after the replacement."""
    deadline = since + RECOVERY_LIMIT_S
    base: tuple[int, int] | None = None
    while time.monotonic() < deadline:
        if base is None:
            current = pick_victim(target, train_pid, watch)
            if current is not None and current != old_pid:
                base = watch.counts()
        else:
            now = watch.counts()
            if now is not None and now[0] > base[0] and now[1] > base[1]:
                return time.monotonic() - since
        time.sleep(0.5)
    return None


def figures_of(run_dir: Path, calm_dir: Path, watch: Watch, kills: list[Kill]) -> Figures:
    episodes = [Episode.FromString(d) for log in run_files.episode_logs(run_dir) for _, d, _ in read_episodes(log)]
    ids = [(e.actor_id, e.seed) for e in episodes]
    seeds = [e.seed for e in episodes]
    chaos, calm = rows(run_dir), rows(calm_dir)
    epochs = [int(r["epoch"]) for r in chaos]

    def per_episode(table: list[dict[str, str]], run: Path) -> float:
        """Updates at the ratio per episode counted after the prefill (owed none): the target's 40
        less the rate limiter's lag at the end (its error buffer at most)."""
        last = table[-1]
        prefill = checkpoint.load(checkpoint.path_in(run))["progress"]["prefill_episodes"]
        return (int(last["updates"]) - int(last["warmup_updates"] or 0)) / max(int(last["episodes"]) - prefill, 1)

    return Figures(
        kills=kills,
        published=len(watch.published),
        stored=len(set(ids)),
        published_not_stored=len(watch.published - set(ids)),
        stored_twice=len(ids) - len(set(ids)),
        epochs_repeated=len(epochs) - len(set(epochs)),
        epochs_missing=len(set(range(1, EPOCHS + 1)) - set(epochs)),
        seeds_repeated=len(seeds) - len(set(seeds)),
        service_restarts=len(run_files.service_restarts(run_dir)),
        updates_per_episode=per_episode(chaos, run_dir),
        final_test_success=float(chaos[-1]["test_success"]),
        calm_final_test_success=float(calm[-1]["test_success"]),
        calm_updates_per_episode=per_episode(calm, calm_dir),
        wall_min=float(chaos[-1]["wall_time_s"]) / 60,
        calm_wall_min=float(calm[-1]["wall_time_s"]) / 60,
    )


def report(figures: Figures) -> str:
    recovered = [k.recovered_s for k in figures.kills if k.recovered_s is not None]
    by_target = {t: sum(k.target == t for k in figures.kills) for t in TARGETS}
    lines = [
        f"kills: {len(figures.kills)} ({', '.join(f'{n} {t}' for t, n in by_target.items())}), "
        f"survived {len(recovered)}",
        "recovery: "
        + (f"median {statistics.median(recovered):.1f} s, max {max(recovered):.1f} s" if recovered else "none"),
        f"episodes: {figures.published} published, {figures.stored} stored, "
        f"{figures.published_not_stored} published but never stored, {figures.stored_twice} stored twice",
        f"repeated: {figures.epochs_repeated} epochs, {figures.seeds_repeated} env seeds; "
        f"missing epochs {figures.epochs_missing}; service restarts {figures.service_restarts}",
        f"updates per episode: {figures.updates_per_episode:.2f} killed, {figures.calm_updates_per_episode:.2f} calm",
        f"final test success: {figures.final_test_success:.2f} killed, {figures.calm_final_test_success:.2f} calm; "
        f"wall {figures.wall_min:.1f} min killed, {figures.calm_wall_min:.1f} min calm",
    ]
    return "\n".join(lines)


def soak(tmp_path: Path, clock: Callable[[], float] = time.monotonic) -> Figures:
    rng = np.random.default_rng(SEED)
    chaos_hub, calm_hub = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    chaos, calm = train(tmp_path, "chaos", chaos_hub), train(tmp_path, "calm", calm_hub)
    watch = Watch(chaos_hub, "chaos")
    kills: list[Kill] = []
    t0 = clock()
    try:
        while chaos.poll() is None:
            wake = clock() + rng.uniform(*KILL_EVERY_S)
            while clock() < wake and chaos.poll() is None:
                time.sleep(0.5)
            target = TARGETS[int(rng.integers(len(TARGETS)))]
            pid = pick_victim(target, chaos.pid, watch)
            if chaos.poll() is not None or pid is None:
                continue
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            kill = Kill(at_s=clock() - t0, target=target, pid=pid)
            kill.recovered_s = wait_recovered(target, pid, chaos.pid, watch, clock())
            kills.append(kill)
            if kill.recovered_s is None and chaos.poll() is None:
                break  # not healed: the assertions say so
        chaos.wait(timeout=RECOVERY_LIMIT_S)
        calm.wait(timeout=3600)
        time.sleep(1.0)  # the last episodes' deliveries
        for run, proc in (("chaos", chaos), ("calm", calm)):
            assert proc.returncode == 0, (
                f"{run}: exit {proc.returncode}\n" + (tmp_path / f"{run}.out").read_text()[-3000:]
            )
        return figures_of(tmp_path / "chaos", tmp_path / "calm", watch, kills)
    finally:
        watch.close()
        for proc in (chaos, calm):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=120)


def test_chaos_soak(tmp_path: Path) -> None:
    figures = soak(tmp_path)
    text = report(figures)
    print("\n" + text)
    if out := os.environ.get("D2SR_SOAK_OUT"):
        Path(out).write_text(json.dumps({**asdict(figures), "report": text}, indent=2))
    assert figures.kills, "the soak killed nothing: too few epochs for its interval"
    assert all(k.recovered_s is not None for k in figures.kills), text
    assert figures.epochs_repeated == figures.epochs_missing == 0, text
    assert figures.seeds_repeated == 0 and figures.stored_twice == 0, text
    targets_restarted = sum(k.target != "actor worker" for k in figures.kills)
    assert figures.service_restarts == targets_restarted, text
    # The ratio holds over the run: short of the target by at most the rate limiter's error buffer
    # at the end, plus an episode in flight at each kill, over the run's episodes.
    lag = default_error_buffer(UPDATES_PER_EPISODE) + UPDATES_PER_EPISODE * (len(figures.kills) + 1)
    slack = lag / (EPOCHS * EPISODES_PER_EPOCH)
    assert abs(figures.updates_per_episode - UPDATES_PER_EPISODE) <= slack, text
