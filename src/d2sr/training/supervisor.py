"""The services of a local run as child processes, watched and healed (`d2sr train`).

A service that dies unexpectedly (a signal, a crash: any exit status but 0 and 2) is started
again, alone, with backoff and within a restart budget, and the run goes on by itself: a
learner resumes from its checkpoint (written at every epoch end, the switch and every reset),
a replay reloads its buffer from the run's episode logs and learns the run's phase from the
learner, actors reconnect and fetch the current weights. Each restart is a start of the run of
its own (config.yaml records it, with its cause), so its random streams are new ones. Exit 2 is
a refusal (bad settings, a method or reward the other services disagree with, a plug-in that
failed): starting it again would fail the same way, so it ends the run. Exit 0 of the learner
is the run's end; of another service, an operator's stop: the run stops, resumable.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from d2sr.core.shutdown import child_env

log = logging.getLogger("d2sr.train")

SERVICES = ("replay", "learner", "actor")
"""In the order they start: the learner and the actors wait for a replay."""
STOP_ORDER = ("learner", "actor", "replay")
"""The learner first (it checkpoints on SIGTERM), then the actors, then the replay."""
EXIT_REFUSED = 2
"""A service's exit status for bad settings or a disagreement: never retried."""
STOP_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class RestartPolicy:
    """How often, and how soon, a dead service is started again."""

    budget: int = 5
    """Restarts allowed within `window_s`; the next death stops the run (resumable). 0: none."""
    window_s: float = 600.0
    """The sliding window the budget counts in."""
    first_delay_s: float = 1.0
    """The wait before a restart when none happened within the window; it doubles with each one that did."""
    max_delay_s: float = 30.0
    """The longest wait before a restart."""

    def __post_init__(self) -> None:
        if self.budget < 0:
            raise ValueError(f"restart budget must be >= 0, got {self.budget}")
        if not self.window_s > 0:
            raise ValueError(f"restart window must be > 0 s, got {self.window_s}")
        if not 0 <= self.first_delay_s <= self.max_delay_s:
            raise ValueError(
                f"restart delays must satisfy 0 <= first ({self.first_delay_s}) <= max ({self.max_delay_s})"
            )


class RestartLedger:
    """The restarts within the policy's window, and what the next one may do."""

    def __init__(self, policy: RestartPolicy, clock: Callable[[], float] = time.monotonic) -> None:
        self.policy = policy
        self._clock = clock
        self._times: deque[float] = deque()
        self.total = 0
        """Restarts over this process's life."""

    def recent(self) -> int:
        now = self._clock()
        while self._times and now - self._times[0] > self.policy.window_s:
            self._times.popleft()
        return len(self._times)

    def allowed(self) -> bool:
        return self.recent() < self.policy.budget

    def delay_s(self) -> float:
        return min(self.policy.first_delay_s * 2 ** self.recent(), self.policy.max_delay_s)

    def record(self) -> None:
        self._times.append(self._clock())
        self.total += 1


def describe_exit(code: int) -> str:
    """A process's end in words: 'killed by SIGKILL', 'exit status 1'."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


@dataclass(frozen=True)
class Verdict:
    """What the services' exits mean for the run."""

    action: str
    """'run' (all alive), 'done' (the learner finished), 'restart' (`services`), 'stop' (the
    run ends with `code`)."""
    services: tuple[str, ...] = ()
    cause: str = ""
    code: int = 0


def judge(exited: Mapping[str, int]) -> Verdict:
    """What to do about the services in `exited` (name: exit status)."""
    if not exited:
        return Verdict("run")
    cause = "; ".join(f"{name} {describe_exit(code)}" for name, code in sorted(exited.items()))
    if exited.get("learner") == 0:
        return Verdict("done", cause=cause)
    if any(code == EXIT_REFUSED for code in exited.values()):
        return Verdict("stop", cause=cause, code=EXIT_REFUSED)
    if any(code == 0 for code in exited.values()):
        return Verdict("stop", cause=f"{cause} (stopped from outside)", code=1)
    return Verdict("restart", tuple(n for n in SERVICES if n in exited), cause)


class ServiceProcesses:
    """The services' processes: started with a config file, each logging to logs/<name>.log."""

    def __init__(self, log_dir: Path, threads: Mapping[str, int]) -> None:
        self.log_dir = log_dir
        self.threads = dict(threads)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, names: Iterable[str], config_path: Path) -> None:
        for name in names:
            self.procs[name] = _spawn(
                f"d2sr.{name}.main", config_path, self.threads[name], self.log_dir / f"{name}.log"
            )

    def exited(self) -> dict[str, int]:
        return {name: code for name, proc in self.procs.items() if (code := proc.poll()) is not None}

    def stop(self, names: Iterable[str] = STOP_ORDER) -> None:
        for name in [n for n in STOP_ORDER if n in set(names)]:
            if name in self.procs:
                _stop(name, self.procs[name], STOP_TIMEOUT_S)


def _spawn(module: str, config_path: Path, threads: int, log_path: Path) -> subprocess.Popen:
    log_file = open(log_path, "ab")  # noqa: SIM115 - handed to the child
    # Thread pools sized per process, so the services never oversubscribe the cores.
    pools = {name: str(threads) for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    try:
        return subprocess.Popen(
            [sys.executable, "-m", module, "--config", str(config_path)],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=child_env({**pools, "PYTHONUNBUFFERED": "1"}),  # they stop should this process die
            start_new_session=True,  # Ctrl-C reaches this process only; it stops the services in order
        )
    finally:
        log_file.close()


def _stop(name: str, proc: subprocess.Popen, timeout_s: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        log.warning("%s did not stop within %.0f s; killing it", name, timeout_s)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
