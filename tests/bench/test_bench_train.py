"""Run-cost benchmark (issue 13, item 5): what a real `d2sr train` costs and does per second.

FetchPush-v4, `--profile cpu` (batch 256, 40 updates per episode, 2 actor workers), each run in
its own --runs-dir, with its own --hub on a free loopback port and --no-multicast. Figures are
over the 3 epochs after the warm-up, from the run's metrics.csv (env_steps, episodes, updates,
wall_time_s). The CPU it used is summed over every process of the run (`d2sr train`, replay,
learner, actor supervisor and workers: they start their own sessions, so they are found
through their /proc parents) from /proc/<pid>/stat utime + stime, between the same epoch ends,
with the machine's idle share from /proc/stat.

Two settings, in interleaved rounds (A B, then B A): today's (`--torch-threads 1`) and the
new one, the default `d2sr train` picks (`learner_threads`, no flag). Where that default is
today's single thread on this machine, the other side is `--torch-threads 2` instead, so that
the thread choice is still measured. Each round's ratio is B / A.

To fit in 10 minutes here, epochs are EPISODES_PER_EPOCH episodes instead of the paper's 50,
with EVAL_EPISODES test episodes each (the paper's 10 per 50, scaled), through a --config TOML
([learner] episodes_per_epoch, eval_episodes). The warm-up is the epochs that end at the first
batch (the replay serves none before it holds 1000 transitions: 2 epochs of 10 episodes), so a
run is `--epochs WARMUP_EPOCHS + 3`. A run still going after RUN_CAP_S is stopped (SIGTERM, as
Ctrl-C) once one epoch after the warm-up is done, and measured to its last epoch; one with no
epoch after the warm-up by RUN_TIMEOUT_S is stopped and measured from the replay's own counters
(ReplayStats over Zenoh: inserted and sampled transitions) from the warm-up's end. A second round
is skipped when it would end past BUDGET_S. The output says all of this. Prints figures;
asserts nothing about speed, only that every run was measured (finite figures above zero).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh
from support.processes import REPO, free_port, proc_stats
from timing import assert_measured

from d2sr.core import codec
from d2sr.core.config import ServiceConfig
from d2sr.core.devices import learner_torch_threads
from d2sr.core.keys import Keys
from d2sr.core.transport import TransportError, open_session, query_one
from d2sr.v1.replay_pb2 import ReplayStats

pytestmark = pytest.mark.bench

ENV = "FetchPush-v4"
EPISODE_STEPS = 50
MIN_SIZE_TO_SAMPLE = 1000
EPISODES_PER_EPOCH = int(os.environ.get("D2SR_BENCH_TRAIN_EPISODES", "10"))
WARMUP_EPOCHS = math.ceil(MIN_SIZE_TO_SAMPLE / (EPISODE_STEPS * EPISODES_PER_EPOCH))
"""Epochs that end with the first batch: the replay serves none before it holds 1000 transitions."""
EPOCHS = WARMUP_EPOCHS + 3
"""The warm-up, then the three measured."""
EVAL_EPISODES = max(1, round(10 * EPISODES_PER_EPOCH / 50))
ROUNDS = int(os.environ.get("D2SR_BENCH_TRAIN_ROUNDS", "2"))
BUDGET_S = float(os.environ.get("D2SR_BENCH_TRAIN_BUDGET_S", "540"))
"""Whole-test wall budget: a round that would end past it is skipped (and said so)."""
RUN_CAP_S = float(os.environ.get("D2SR_BENCH_TRAIN_CAP_S", "200"))
"""A run still going after this long is stopped at its next epoch end (one measured epoch at least)."""
RUN_TIMEOUT_S = float(os.environ.get("D2SR_BENCH_TRAIN_TIMEOUT_S", "240"))
"""A run with no epoch done after the warm-up by then is stopped and measured from the replay's
own counters (ReplayStats: inserted and sampled transitions) instead of metrics.csv."""
POLL_S = 0.5
CLK_TCK = os.sysconf("SC_CLK_TCK")
ROLES = ("learner", "replay", "actor", "train")


# --- CPU accounting from /proc ----------------------------------------------------------------


def proc_table() -> dict[int, tuple[int, int, int]]:
    """pid -> (parent pid, utime + stime ticks, start time) of every live, non-zombie process."""
    return {pid: (int(f[1]), int(f[11]) + int(f[12]), int(f[19])) for pid, f in proc_stats().items()}


def tree(root: int, table: dict[int, tuple[int, int, int]]) -> list[int]:
    """`root` and every live process below it (own sessions included)."""
    found, frontier = [root] if root in table else [], [root]
    while frontier:
        kids = [pid for pid, (ppid, _, _) in table.items() if ppid in frontier]
        found += kids
        frontier = kids
    return found


def role_of(pid: int, root: int, table: dict[int, tuple[int, int, int]], memo: dict[int, str]) -> str:
    """learner / replay / actor (supervisor, forkserver and workers) / train (the hub process),
    from the cmdline of `pid` or its nearest named ancestor. `memo` lives for one sample only: a
    child caught between fork and exec still shows its parent's cmdline."""
    if pid in memo:
        return memo[pid]
    role = "train"
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        cmdline = ""
    for name in ("learner", "replay", "actor"):
        if f"d2sr.{name}.main" in cmdline:
            role = name
            break
    else:
        parent = table.get(pid, (0, 0, 0))[0]
        if pid != root and parent in table:
            role = role_of(parent, root, table, memo)
    memo[pid] = role
    return role


def machine_ticks() -> tuple[int, int]:
    """(idle + iowait, total) jiffies of all cores, from /proc/stat."""
    with open("/proc/stat") as f:
        values = [int(x) for x in f.readline().split()[1:]]
    return values[3] + values[4], sum(values[:8])


@dataclasses.dataclass
class Snapshot:
    """Cumulative CPU ticks per pid (each pid's last sample), the machine's jiffies, the time."""

    t: float
    ticks: dict[int, int]
    machine: tuple[int, int]
    replay: tuple[int, int, int] | None = None
    """The replay's (inserted transitions, inserted episodes, sampled transitions), if it answered."""


@dataclasses.dataclass
class CpuTracker:
    """Samples a process tree's CPU ticks; `snapshot()` marks a point (an epoch's end), and
    `between(a, b)` gives the cores busy per role from one mark to another. A pid that ends in
    between counts up to its last sample."""

    root: int
    last: dict[int, int] = dataclasses.field(default_factory=dict)
    roles: dict[int, str] = dataclasses.field(default_factory=dict)
    seen: dict[int, int] = dataclasses.field(default_factory=dict)
    """pid -> start time of every process of the tree sampled so far (to clean up after a crash)."""

    def sample(self) -> None:
        table = proc_table()
        memo: dict[int, str] = {}
        for pid in tree(self.root, table):
            self.roles[pid] = role_of(pid, self.root, table, memo)
            self.seen[pid] = table[pid][2]
            self.last[pid] = table[pid][1]

    def snapshot(self) -> Snapshot:
        self.sample()
        return Snapshot(time.monotonic(), dict(self.last), machine_ticks())

    def between(self, a: Snapshot, b: Snapshot) -> tuple[dict[str, float], float]:
        """(cores busy per role and "all", machine idle share) from `a` to `b`."""
        wall = max(b.t - a.t, 1e-9)
        cores = dict.fromkeys(ROLES, 0.0)
        for pid, ticks in b.ticks.items():
            cores[self.roles.get(pid, "train")] += (ticks - a.ticks.get(pid, 0)) / CLK_TCK / wall
        cores["all"] = sum(cores[r] for r in ROLES)
        idle, total = b.machine[0] - a.machine[0], b.machine[1] - a.machine[1]
        return cores, idle / total if total > 0 else float("nan")


# --- one run ------------------------------------------------------------------------------------


@dataclasses.dataclass
class RunResult:
    label: str
    threads: int
    epochs: str
    """The epochs measured, e.g. "3-5"."""
    env_steps_per_s: float
    updates_per_s: float
    updates_per_episode: float
    cores: dict[str, float]
    machine_idle: float
    window_s: float
    total_s: float


def read_rows(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def d2sr_command() -> list[str]:
    script = Path(sys.executable).with_name("d2sr")
    return [str(script)] if script.exists() else [sys.executable, "-m", "d2sr.cli.main"]


def stop_run(proc: subprocess.Popen[bytes], tracker: CpuTracker) -> None:
    """SIGTERM to `d2sr train` (it stops its services in order), then SIGKILL whatever is left
    of the processes this run started (seen in its tree, same pid and start time)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(60)
    deadline = time.monotonic() + 10.0
    while True:
        table = proc_table()
        left = [pid for pid, t0 in tracker.seen.items() if pid != proc.pid and table.get(pid, (0, 0, -1))[2] == t0]
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def train_once(label: str, flags: list[str], root: Path, config: Path, index: int) -> RunResult:
    """One `d2sr train` of EPOCHS epochs, stopped early (SIGTERM, as Ctrl-C) once RUN_CAP_S
    have passed and at least one epoch after the warm-up is done; figures from the end of the
    warm-up to the last epoch done."""
    run = f"bench{index}"
    runs_dir = root / f"runs{index}"
    run_dir = runs_dir / run
    hub = f"tcp/127.0.0.1:{free_port()}"
    cmd = [
        *d2sr_command(),
        "train",
        "--profile",
        "cpu",
        "--env",
        ENV,
        "--config",
        str(config),
        "--epochs",
        str(EPOCHS),
        "--run",
        run,
        "--runs-dir",
        str(runs_dir),
        "--hub",
        hub,
        "--no-multicast",
        *flags,
    ]
    log_path = root / f"{run}.log"
    start = time.monotonic()
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True, env=dict(os.environ)
        )
    tracker = CpuTracker(proc.pid)
    marks: dict[int, Snapshot] = {}  # epochs done -> snapshot when that row appeared
    capped = timed_out = False
    final: Snapshot | None = None
    session: zenoh.Session | None = None
    try:
        while proc.poll() is None:
            n = len(read_rows(run_dir / "metrics.csv"))
            if n and n not in marks:
                if session is None:
                    session = open_session(ServiceConfig(connect=(hub,), multicast=False))
                marks[n] = tracker.snapshot()
                marks[n].replay = replay_counts(session, run)
            else:
                tracker.sample()
            elapsed = time.monotonic() - start
            if n > WARMUP_EPOCHS and elapsed > RUN_CAP_S:
                capped = True
                break
            if elapsed > RUN_TIMEOUT_S and n <= WARMUP_EPOCHS and session is not None:
                final = tracker.snapshot()
                final.replay = replay_counts(session, run)
                timed_out = True
                break
            if elapsed > 2 * RUN_TIMEOUT_S:
                pytest.fail(f"{label}: d2sr train did not finish its warm-up in {2 * RUN_TIMEOUT_S:.0f} s")
            time.sleep(POLL_S)
    finally:
        if session is not None:
            session.close()
        stop_run(proc, tracker)
    total = time.monotonic() - start
    rows = read_rows(run_dir / "metrics.csv")
    if (proc.returncode != 0 and not (capped or timed_out)) or not marks:
        tail = log_path.read_text(errors="replace")[-3000:]
        pytest.fail(f"{label}: d2sr train exited {proc.returncode} with {len(rows)} epochs:\n{tail}")
    learner_cfg = (yaml.safe_load((run_dir / "config.yaml").read_text()) or {}).get("learner", {})
    threads = int(learner_cfg.get("torch_threads") or 0)
    # The warm-up's row and a later one can appear in one poll (two epochs end at one batch):
    # the CPU window then starts at the nearest earlier mark.
    early = [n for n in marks if n <= WARMUP_EPOCHS]
    begin = marks[max(early)] if early else marks[min(marks)]
    done = [n for n in marks if WARMUP_EPOCHS < n <= len(rows)]
    if done:
        last_n = max(done)
        first, last = rows[WARMUP_EPOCHS - 1], rows[last_n - 1]

        def delta(name: str) -> float:
            return float(last[name]) - float(first[name])

        wall = delta("wall_time_s")
        cores, idle = tracker.between(begin, marks[last_n])
        return RunResult(
            label=label,
            threads=threads,
            epochs=f"{WARMUP_EPOCHS + 1}-{last_n}" + (" (capped)" if last_n < EPOCHS else ""),
            env_steps_per_s=delta("env_steps") / wall,
            updates_per_s=delta("updates") / wall,
            updates_per_episode=delta("updates") / max(delta("episodes"), 1.0),
            cores=cores,
            machine_idle=idle,
            window_s=wall,
            total_s=total,
        )
    # No epoch after the warm-up in RUN_TIMEOUT_S: the replay's counters over the same window.
    assert final is not None
    cores, idle = tracker.between(begin, final)
    wall = final.t - begin.t
    nan = float("nan")
    steps = episodes = updates = nan
    if begin.replay is not None and final.replay is not None:
        steps, episodes = final.replay[0] - begin.replay[0], final.replay[1] - begin.replay[1]
        updates = final.replay[2] - begin.replay[2]
    return RunResult(
        label=label,
        threads=threads,
        epochs="none: ReplayStats",
        env_steps_per_s=steps / wall,
        updates_per_s=updates / wall,
        updates_per_episode=updates / episodes if episodes else nan,
        cores=cores,
        machine_idle=idle,
        window_s=wall,
        total_s=total,
    )


def replay_counts(session: zenoh.Session, run: str) -> tuple[int, int, int] | None:
    """The replay's (inserted transitions, inserted episodes, sampled batches), or None."""
    try:
        stats = codec.parse(ReplayStats, query_one(session, Keys(run).replay_stats, timeout_s=3.0))
    except (TransportError, codec.CodecError):
        return None
    return int(stats.inserted_transitions), int(stats.inserted_episodes), int(stats.sampled_batches)


# --- the benchmark --------------------------------------------------------------------------------


def print_run(i: int, r: RunResult) -> None:
    c = r.cores
    print(
        f"  {i:<3} {r.label:<26} {r.threads:>7} {r.epochs:<14} {r.env_steps_per_s:>9.1f} {r.updates_per_s:>10.1f} "
        f"{r.updates_per_episode:>9.1f} {c['all']:>6.2f} = {c['learner']:.2f} / {c['replay']:.2f} / "
        f"{c['actor']:.2f} / {c['train']:.2f} {r.machine_idle:>8.1%} {r.window_s:>7.0f} s {r.total_s:>6.0f} s"
    )


def spread(values: list[float]) -> str:
    if not values:
        return "n/a"
    return f"{statistics.median(values):.3f} [{min(values):.3f}-{max(values):.3f}]"


@pytest.mark.timeout(1200)
def test_train_run_cost(tmp_path: Path) -> None:
    """Today's learner threads against the new default (or 2), interleaved; figures printed."""
    cores = os.cpu_count() or 1
    default = learner_torch_threads("cpu", cores, 1)
    today = ("today: --torch-threads 1", ["--torch-threads", "1"])
    if default != 1:
        new = (f"new: default ({default} threads)", [])
        note = f"the new default: learner_threads({cores} cores, 1 run) = {default}, no flag"
    else:
        new = ("new: --torch-threads 2", ["--torch-threads", "2"])
        note = (
            f"learner_threads({cores} cores, 1 run) = 1 is today's setting on this machine, so the other "
            "side is --torch-threads 2 (the thread choice measured)"
        )
    config = tmp_path / "bench.toml"
    config.write_text(f"[learner]\nepisodes_per_epoch = {EPISODES_PER_EPOCH}\neval_episodes = {EVAL_EPISODES}\n")
    load0 = os.getloadavg()
    print()
    print(
        f"d2sr train run cost: {ENV}, --profile cpu (batch 256, 40 updates per episode, 2 actor workers), "
        f"--epochs {EPOCHS} of {EPISODES_PER_EPOCH} episodes (REDUCED from the paper's 50 via --config [learner] "
        f"episodes_per_epoch, with eval_episodes = {EVAL_EPISODES}, the paper's 10 per 50); warm-up = epoch(s) "
        f"1-{WARMUP_EPOCHS} (they end together at the first batch, once the replay holds {MIN_SIZE_TO_SAMPLE} "
        f"transitions); figures over epochs {WARMUP_EPOCHS + 1}-{EPOCHS} from metrics.csv, or to the last epoch "
        f"done when a run is stopped at its {RUN_CAP_S:.0f} s cap; a run with no epoch after the warm-up in "
        f"{RUN_TIMEOUT_S:.0f} s is measured from the replay's ReplayStats counters instead (epochs: none)"
    )
    print(f"  A = {today[0]}; B = {new[0]} ({note})")
    print(
        f"  machine: {cores} cores, load average {load0[0]:.2f} / {load0[1]:.2f} (1/5 min) at the start: LOADED "
        "(other training runs share the cores), so absolute rates are low and the idle share says little"
    )
    print(
        f"  {'run':<3} {'setting':<26} {'threads':>7} {'epochs':<14} {'env st/s':>9} {'updates/s':>10} {'upd/ep':>9} "
        f"{'cores busy (learner / replay / actors / train)':<47} {'m. idle':>8} {'window':>9} {'run':>8}"
    )
    results: list[tuple[int, RunResult, RunResult]] = []
    started = time.monotonic()
    i = 0
    for rnd in range(ROUNDS):
        elapsed = time.monotonic() - started
        if rnd > 0 and elapsed + elapsed / rnd > BUDGET_S:
            print(f"  round {rnd + 1} skipped: it would end past the {BUDGET_S:.0f} s budget ({elapsed:.0f} s so far)")
            break
        pair: dict[str, RunResult] = {}
        for label, flags in (today, new) if rnd % 2 == 0 else (new, today):
            i += 1
            pair[label] = train_once(label, flags, tmp_path, config, i)
            print_run(i, pair[label])
        results.append((rnd, pair[today[0]], pair[new[0]]))
    assert results, "no round ran"
    for _, *runs in results:  # every run measured, before any ratio of them
        for r in runs:
            figures = ("env_steps_per_s", "updates_per_s", "updates_per_episode", "window_s", "total_s")
            assert_measured(**{f"{r.label}: {name}": getattr(r, name) for name in figures}, cores_all=r.cores["all"])
            assert 0.0 <= r.machine_idle <= 1.0, f"{r.label}: machine idle {r.machine_idle}"

    def ratios(field: str) -> list[float]:
        return [getattr(b, field) / getattr(a, field) for _, a, b in results]

    def med(field: str, side: int) -> float:
        return statistics.median(getattr(r[1 + side], field) for r in results)

    print(f"  B / A per round ({len(results)} round(s), median [min-max]):")
    print(f"    env steps/s      {spread(ratios('env_steps_per_s'))}   (issue target >= 1.6)")
    print(f"    updates/s        {spread(ratios('updates_per_s'))}")
    print(f"    updates/episode  A {med('updates_per_episode', 0):.1f}, B {med('updates_per_episode', 1):.1f} (40 set)")
    busy = [(a.cores["all"], b.cores["all"]) for _, a, b in results]
    idle = [(a.machine_idle, b.machine_idle) for _, a, b in results]
    print(
        f"    cores busy       A {statistics.median(x for x, _ in busy):.2f}, B {statistics.median(y for _, y in busy):.2f} "
        f"of {cores}"
    )
    print(
        f"    machine idle     A {statistics.median(x for x, _ in idle):.1%}, B {statistics.median(y for _, y in idle):.1%} "
        "(issue target <= 15 %; here the other runs take any idle core)"
    )
    load1 = os.getloadavg()
    print(f"  load average at the end: {load1[0]:.2f} / {load1[1]:.2f}; whole test {time.monotonic() - started:.0f} s")
