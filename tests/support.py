"""Helpers for tests: free ports, service processes, polling. Fixtures are in conftest.py."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from d2sr.core import codec
from d2sr.core.envs import env_spec
from d2sr.v1.episode_pb2 import Episode

REPO = Path(__file__).resolve().parent.parent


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

    def terminate(self, timeout_s: float = 15.0) -> int:
        """SIGTERM, then wait; SIGKILL the whole process group if it does not stop in time."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            raise AssertionError(f"{self.module} ignored SIGTERM for {timeout_s} s:\n{self.log()}") from None
        finally:
            self._log.close()

    def kill(self) -> None:
        """kill -9 of the process (not its children)."""
        self.proc.kill()
        self.proc.wait()


def wait_until(predicate: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.05) -> object:
    """Poll `predicate` until it returns something truthy; fail naming `what` on time-out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes of a process group, from /proc."""
    pids = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.append(int(name))
    return pids


def random_episode(rng: np.random.Generator, env_id: str, actor_id: str, index: int, phase: int = 1) -> Episode:
    """A valid Episode of `env_id` shapes with random content (is_success all 0)."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    ep = Episode(env_id=env_id, actor_id=actor_id, episode_index=index, phase=phase)  # type: ignore[arg-type]
    codec.encode(rng.normal(size=(t + 1, spec.obs_dim)).astype(np.float32), ep.observation)
    codec.encode(rng.normal(size=(t + 1, spec.goal_dim)).astype(np.float32), ep.achieved_goal)
    codec.encode(rng.normal(size=(t, spec.goal_dim)).astype(np.float32), ep.desired_goal)
    codec.encode(rng.uniform(-1, 1, size=(t, spec.act_dim)).astype(np.float32), ep.action)
    codec.encode(np.zeros(t, np.float32), ep.is_success)
    return ep


def random_batch(
    batch_size: int, obs_dim: int, goal_dim: int, act_dim: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """A synthetic raw TD3 batch of the right shapes, sparse rewards and the sparse target clip."""
    from d2sr.core.methods import SPARSE
    from d2sr.core.target_clip import TargetClip

    f = np.float32
    low, high = TargetClip.of("reward", "r3", 0.98).bounds(np.full(batch_size, SPARSE))
    return {
        "obs": rng.normal(size=(batch_size, obs_dim)).astype(f),
        "goal": rng.normal(size=(batch_size, goal_dim)).astype(f),
        "action": rng.uniform(-1, 1, size=(batch_size, act_dim)).astype(f),
        "reward": -rng.integers(0, 2, size=batch_size).astype(f),
        "next_obs": rng.normal(size=(batch_size, obs_dim)).astype(f),
        "target_low": low,
        "target_high": high,
    }


def time_update(
    batch_size: int,
    *,
    env_id: str = "FetchPush-v4",
    hidden_sizes: Sequence[int] = (256, 256, 256),
    device: str = "cpu",
    repeats: int = 20,
    warmup: int = 3,
) -> float:
    """Seconds one TD3 update of `batch_size` takes here (normalisation included), median of
    `repeats`. The replay benchmark divides its sample latency by it."""
    import torch

    from d2sr.core.config import LearnerConfig
    from d2sr.core.normalizer import Normalizer
    from d2sr.learner.td3 import TD3, TD3Params, make_batch

    spec = env_spec(env_id)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, hidden_sizes, TD3Params.of(LearnerConfig()), device)
    obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
    raw = random_batch(batch_size, spec.obs_dim, spec.goal_dim, spec.act_dim, np.random.default_rng(0))
    times = []
    for i in range(warmup + repeats):
        start = time.perf_counter()
        obs_norm.update(raw["obs"])
        goal_norm.update(raw["goal"])
        td3.update(make_batch(**raw, obs_norm=obs_norm, goal_norm=goal_norm, device=device))
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return float(np.median(times))
