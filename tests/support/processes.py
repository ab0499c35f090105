"""Processes the tests start and watch: free ports, service processes (`python -m MODULE`),
polling, /proc walks (process groups, descendants, a frozen picture of a run) and `d2sr`
commands as a user types them, with the settings of runs that train in seconds."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# -- processes and polling -----------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServiceProcess:
    """A service run as a real process (`python -m MODULE ARGS`), output kept in a log file."""

    def __init__(self, module: str, args: Sequence[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.module = module
        self.args = list(args)
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - lives as long as the process
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *self.args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=full_env,
            cwd=REPO,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        if not self._log.closed:  # still readable after terminate(), e.g. in an assert message
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_for_log(self, text: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if not self.alive():
                raise AssertionError(
                    f"{self.module} exited ({self.proc.returncode}) before logging {text!r}:\n{self.log()}"
                )
            time.sleep(0.1)
        raise AssertionError(f"{self.module} did not log {text!r} within {timeout_s} s:\n{self.log()}")

    def send_sigterm(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)

    def wait_or_kill(self, timeout_s: float) -> int | None:
        """The exit code within `timeout_s`; past that, SIGKILL of the whole process group and None."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            return None

    def terminate(self, timeout_s: float = 15.0) -> int:
        """SIGTERM, then wait; SIGKILL the whole process group and fail if it does not stop in time."""
        self.send_sigterm()
        try:
            code = self.wait_or_kill(timeout_s)
            if code is None:
                raise AssertionError(f"{self.module} ignored SIGTERM for {timeout_s} s:\n{self.log()}")
            return code
        finally:
            self._log.close()

    def kill(self) -> None:
        """kill -9 of the process (not its children)."""
        self.proc.kill()
        self.proc.wait()


def stop_all(procs: Sequence[ServiceProcess], timeout_s: float = 15.0) -> None:
    """Teardown: SIGTERM to every one first (they stop in parallel), then wait for each, SIGKILL
    what does not stop, and whatever is left of each process group (orphaned workers)."""
    for proc in procs:
        proc.send_sigterm()
    for proc in procs:
        proc.wait_or_kill(timeout_s)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc._log.close()


def wait_until(predicate: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.05) -> object:
    """Poll `predicate` until it returns something truthy; fail naming `what` on time-out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def proc_stats() -> dict[int, list[str]]:
    """pid -> the fields of /proc/<pid>/stat after the command name (state first), for every
    live, non-zombie process."""
    stats: dict[int, list[str]] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        if fields[0] != "Z":
            stats[int(name)] = fields
    return stats


def group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes of a process group, from /proc."""
    return [pid for pid, fields in proc_stats().items() if int(fields[2]) == pgid]


def descendants(pid: int) -> list[int]:
    """Live processes started by `pid`, at any depth (in any session or group), from /proc."""
    children: dict[int, list[int]] = {}
    for child, fields in proc_stats().items():
        children.setdefault(int(fields[1]), []).append(child)
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


@contextlib.contextmanager
def frozen(pid: int) -> Iterator[None]:
    """`pid` and everything it started stopped (SIGSTOP) for the block, then continued: a still
    picture of a live run for a check that would otherwise race it. Keep the block short (well
    under Zenoh's 10 s lease)."""
    stopped: list[int] = []
    try:
        while new := [p for p in [pid, *descendants(pid)] if p not in stopped]:  # until none spawns
            for member in new:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(member, signal.SIGSTOP)
                stopped.append(member)
        yield
    finally:
        for member in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(member, signal.SIGCONT)


# -- d2sr commands as a user types them ------------------------------------------------------

BIN = Path(sys.executable).parent
TINY = """
[learner]
episodes_per_epoch = 2
eval_episodes = 1
batch_size = 32
hidden_sizes = [32]
[train]
updates_per_episode = 6.25  # 4 sampled transitions per inserted one at batch 32
[replay]
min_size_to_sample = 100
"""
"""Settings of an experiment's runs that train in seconds (FetchReach, batch 32, 2-episode epochs)."""


SMALL_RUN = """
[learner]
episodes_per_epoch = 4
eval_episodes = 2
batch_size = 64
hidden_sizes = [64, 64]
weights_every = 10
[train]
updates_per_episode = 15.625  # 20 sampled transitions per inserted one at batch 64
[replay]
min_size_to_sample = 200
"""
"""Settings of a `d2sr train` run whose FetchReach epochs (4 episodes) take seconds."""


def run_d2sr(
    *args: str,
    timeout: float = 600,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    script: str = "d2sr",
) -> subprocess.CompletedProcess[str]:
    """`d2sr ARGS` in a subprocess, output captured as text: the one way the tests run a command.
    `env` is the whole environment (None: this process's), `cwd` the directory it runs in (None:
    this one), `script` another console script of this environment (`d2sr-actor`, ...)."""
    return subprocess.run([str(BIN / script), *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)


def tiny_experiment_args(tmp_path: Path, *extra: str) -> list[str]:
    """`d2sr experiment` options for a tiny FetchReach experiment in `tmp_path` (TINY settings)."""
    settings = tmp_path / "tiny.toml"
    settings.write_text(TINY)
    return ["--env", "FetchReach-v4", "--epochs", "2", "--switch-epoch", "1", "--actors", "1",
            "--runs-dir", str(tmp_path), "--config", str(settings), "--no-multicast", *extra]  # fmt: skip
