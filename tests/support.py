"""Helpers shared by the test modules (which never import each other): free ports, service
processes, polling, queries to running services, episode and weights factories, hostile-input
helpers and their oracle. Fixtures are in conftest.py.
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml
import zenoh

from d2sr.core import codec
from d2sr.core.envs import ENVS, env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import DENSE
from d2sr.core.transport import query_one
from d2sr.v1.episode_pb2 import Episode
from d2sr.v1.learner_pb2 import ActorStatus, ControlReply, ControlRequest, NormalizerState, PolicyWeights
from d2sr.v1.replay_pb2 import ReplayStats, SampleBatch
from d2sr.v1.tensor_pb2 import DType, Tensor

if TYPE_CHECKING:
    from d2sr.core.networks import Actor

REPO = Path(__file__).resolve().parent.parent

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


# -- queries to running services -----------------------------------------------------------


def replay_stats(session: zenoh.Session, run: str, timeout_s: float = 10.0) -> ReplayStats:
    return codec.parse(ReplayStats, query_one(session, Keys(run).replay_stats, timeout_s=timeout_s))


def control(session: zenoh.Session, run: str, command: str | bytes, timeout_s: float = 30.0) -> ControlReply:
    """The learner's reply to a command, or to raw bytes (hostile input) sent as they are."""
    payload = command if isinstance(command, bytes) else ControlRequest(command=command).SerializeToString()
    return codec.parse(ControlReply, query_one(session, Keys(run).control, payload, timeout_s=timeout_s))


def actor_status(session: zenoh.Session, run: str, actor_id: str, timeout_s: float = 10.0) -> ActorStatus:
    return codec.parse(ActorStatus, query_one(session, Keys(run).actor_status(actor_id), timeout_s=timeout_s))


_PUBLISHER = r"""
import pickle, sys, time
import zenoh
from d2sr.core.config import ServiceConfig
from d2sr.core.transport import open_session, reliable_publisher

job = pickle.loads(open(sys.argv[1], "rb").read())
session = open_session(ServiceConfig(connect=(job["endpoint"],), multicast=False))
publishers = {}
for key, _ in job["items"]:
    if key not in publishers:
        publishers[key] = reliable_publisher(session, key)
deadline = time.monotonic() + 20
for pub in publishers.values():
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
for key, payload in job["items"]:
    publishers[key].put(payload)
time.sleep(0.5)
for pub in publishers.values():
    pub.undeclare()
session.close()
print("published", len(job["items"]))
"""


def publish_from_process(tmp_path: Path, endpoint: str, items: list[tuple[str, bytes]]) -> None:
    """Publish (key, payload) items from a separate process, reliably, once subscribers match."""
    job = tmp_path / f"job-{time.monotonic_ns()}.pkl"
    job.write_bytes(pickle.dumps({"endpoint": endpoint, "items": items}))
    out = subprocess.run(
        [sys.executable, "-c", _PUBLISHER, str(job)], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "published" in out.stdout, out.stderr


# -- episodes and batches ------------------------------------------------------------------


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


def independent_reward(
    name: str, gripper: np.ndarray, achieved: np.ndarray, goal: np.ndarray, has_object: bool
) -> np.ndarray:
    """docs/design.md §1's table, written out again on purpose (not via d2sr.core.rewards)."""
    g = np.asarray(gripper, np.float64)
    a = np.asarray(achieved, np.float64)
    d = np.asarray(goal, np.float64)
    d2 = np.sqrt(((a - d) ** 2).sum(axis=-1))
    d1 = np.sqrt(((g - a) ** 2).sum(axis=-1)) if has_object else np.zeros_like(d2)
    if name == "r1":
        return -d2
    if name == "r2":
        return -d1 - d2
    if name == "r3":
        return (1 - np.tanh(d1)) + (1 - np.tanh(d2))
    if name == "r4":
        return 1 - d1 - d2
    if name == "sparse":
        return np.where(d2 > 0.05, -1.0, 0.0)
    raise AssertionError(name)


def random_arrays(rng: np.random.Generator, env_id: str = "FetchPush-v4", marker: float = 0.0) -> dict[str, np.ndarray]:
    """Plausible episode arrays; goals close enough that the sparse reward takes both values.
    observation[:, 3] = `marker` tells tests which batch of episodes a transition came from."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    obs = rng.normal(0, 0.05, (t + 1, spec.obs_dim)).astype(np.float32) + 1.0
    obs[:, 3] = marker
    ag = (obs[:, 0:3] + rng.normal(0, 0.04, (t + 1, 3))).astype(np.float32)
    goal = np.repeat(ag[-1:] + rng.normal(0, 0.04, (1, 3)), t, axis=0).astype(np.float32)
    if not spec.has_object:
        ag = obs[:, 0:3].copy()
    action = rng.uniform(-1, 1, (t, spec.act_dim)).astype(np.float32)
    success = (np.linalg.norm(ag[1:] - goal, axis=-1) < 0.05).astype(np.float32)
    return {"observation": obs, "achieved_goal": ag, "desired_goal": goal, "action": action, "is_success": success}


def coded_arrays(episode_id: int, env_id: str = "FetchPush-v4") -> dict[str, np.ndarray]:
    """Arrays whose values encode (episode, t): achieved_goal[t] = (episode, t, 1),
    desired_goal[t] = (episode, t, -1), observation[t, 0:3] = (episode, t, 7), action[t, 0] = t."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    steps = np.arange(t + 1, dtype=np.float32)
    obs = np.zeros((t + 1, spec.obs_dim), np.float32)
    obs[:, 0], obs[:, 1], obs[:, 2] = episode_id, steps, 7
    ag = np.stack([np.full(t + 1, episode_id), steps, np.ones(t + 1)], axis=1).astype(np.float32)
    goal = np.stack([np.full(t, episode_id), steps[:t], -np.ones(t)], axis=1).astype(np.float32)
    action = np.zeros((t, spec.act_dim), np.float32)
    action[:, 0] = steps[:t]
    return {
        "observation": obs,
        "achieved_goal": ag,
        "desired_goal": goal,
        "action": action,
        "is_success": np.zeros(t, np.float32),
    }


def make_episode(
    arrays: dict[str, np.ndarray],
    env_id: str = "FetchPush-v4",
    actor_id: str = "a-0",
    index: int = 0,
    restarts: int = 0,
) -> Episode:
    """An Episode message of `arrays` (no check: bad arrays make bad episodes)."""
    ep = Episode(env_id=env_id, actor_id=actor_id, episode_index=index, phase=DENSE, restarts=restarts)
    for name, array in arrays.items():
        codec.encode(array, getattr(ep, name))
    return ep


def pushed_episode(
    start: tuple[float, float, float], end: tuple[float, float, float], goal: tuple[float, float, float]
) -> Episode:
    """A FetchPush episode whose object goes from `start` to `end` in a straight line, its goal
    at `goal` (is_success where the object is within 5 cm of it)."""
    arrays = random_arrays(np.random.default_rng(0))
    t = env_spec("FetchPush-v4").episode_steps
    path = np.linspace(start, end, t + 1).astype(np.float32)
    arrays["achieved_goal"] = path
    arrays["desired_goal"] = np.repeat(np.float32([goal]), t, axis=0)
    arrays["is_success"] = (np.linalg.norm(path[1:] - np.float32(goal), axis=-1) < 0.05).astype(np.float32)
    return make_episode(arrays)


def decode_batch(batch: SampleBatch) -> dict[str, np.ndarray]:
    """Every field of a replay SampleBatch as an array."""
    names = (
        "observation",
        "action",
        "reward",
        "next_observation",
        "goal",
        "next_achieved_goal",
        "relabeled",
        "reward_phase",
    )
    return {n: codec.decode(getattr(batch, n), n) for n in names}


def check_her_batch(b: dict[str, np.ndarray], steps: int, k: int) -> None:
    """The future-goal rule on a batch drawn from coded episodes (see coded_arrays)."""
    rel = b["relabeled"]
    ep = b["observation"][:, 0]
    t = b["observation"][:, 1]
    assert np.array_equal(b["action"][:, 0], t)
    assert np.array_equal(b["next_observation"][:, 0], ep) and np.array_equal(b["next_observation"][:, 1], t + 1)
    assert np.array_equal(b["next_achieved_goal"][:, :2], np.stack([ep, t + 1], axis=1))
    goal = b["goal"]
    # Not relabelled: the episode's own desired goal at t.
    assert np.array_equal(goal[~rel], np.stack([ep, t, -np.ones_like(t)], axis=1)[~rel])
    # Relabelled: the achieved goal at t' in [t+1, T] of the same episode.
    assert np.all(goal[rel, 2] == 1) and np.array_equal(goal[rel, 0], ep[rel])
    assert np.all(goal[rel, 1] >= t[rel] + 1) and np.all(goal[rel, 1] <= steps)
    n = len(rel)
    p = 1 - 1 / (1 + k)
    sd = math.sqrt(n * p * (1 - p)) if 0 < p < 1 else 0
    assert abs(rel.sum() - n * p) <= 5 * sd + 1e-9


def bad_inputs() -> list[tuple[str, str, bytes]]:
    """(expected reason, actor id of the key, payload) for every bad-input class."""
    rng = np.random.default_rng(9)
    good = random_arrays(rng)
    out: list[tuple[str, str, bytes]] = [("unparsable", "a-0", b"\x0a\xff\xff\xff\x01garbage")]
    wrong_shape = dict(good, observation=good["observation"][:, :10].copy())
    out.append(("bad_shape", "a-0", make_episode(wrong_shape).SerializeToString()))
    wrong_dtype = dict(good, action=good["action"].astype(np.float64))
    out.append(("bad_dtype", "a-0", make_episode(wrong_dtype).SerializeToString()))
    nan = {k: v.copy() for k, v in good.items()}
    nan["achieved_goal"][3, 1] = np.nan
    out.append(("non_finite", "a-0", make_episode(nan).SerializeToString()))
    inf = {k: v.copy() for k, v in good.items()}
    inf["desired_goal"][0, 0] = np.inf
    out.append(("non_finite", "a-0", make_episode(inf).SerializeToString()))
    short = make_episode(good)
    short.observation.data = short.observation.data[:-4]
    out.append(("bad_size", "a-0", short.SerializeToString()))
    out.append(("unknown_env", "a-0", make_episode(good, env_id="CartPole-v1").SerializeToString()))
    out.append(
        (
            "wrong_env",
            "a-0",
            make_episode(random_arrays(rng, "FetchReach-v4"), env_id="FetchReach-v4").SerializeToString(),
        )
    )
    out.append(("actor_mismatch", "a-1", make_episode(good, actor_id="a-0").SerializeToString()))
    out.append(("oversized", "a-0", b"\x00" * 300_000))
    bad_success = dict(good, is_success=np.full(50, 0.5, np.float32))
    out.append(("bad_value", "a-0", make_episode(bad_success).SerializeToString()))
    unspecified = make_episode(good)
    unspecified.action.dtype = DType.DTYPE_UNSPECIFIED
    out.append(("bad_dtype", "a-0", unspecified.SerializeToString()))
    return out


# -- hostile input: damage, mutations and the replay's contract as an oracle --------------


def damaged(payload: bytes, how: tuple | None) -> bytes:
    """Byte-level damage: ("truncate", at), ("flip", at, xor) or ("insert", at, bytes); at in [0, 1]."""
    if how is None or not payload:
        return payload
    at = min(int(how[1] * len(payload)), len(payload) - 1)
    if how[0] == "truncate":
        return payload[:at]
    if how[0] == "flip":
        return payload[:at] + bytes([payload[at] ^ how[2]]) + payload[at + 1 :]
    return payload[:at] + how[2] + payload[at:]


def mutate_tensor(tensor: Tensor, mutation: tuple) -> None:
    """A structured mutation of a Tensor in place: dtype, shape, data cut / added, one value, float64."""
    kind = mutation[0]
    if kind == "dtype":
        tensor.dtype = mutation[1] if 0 <= mutation[1] <= 6 else tensor.dtype  # proto3 enums are open, but
        if not 0 <= mutation[1] <= 6:  # the Python setter refuses unknown values: go through bytes
            raw = tensor.SerializeToString() + bytes([0x08]) + varint(mutation[1] & (2**64 - 1))
            tensor.ParseFromString(raw)
    elif kind == "shape":
        del tensor.shape[:]
        tensor.shape.extend(mutation[1])
    elif kind == "data_cut":
        tensor.data = tensor.data[: max(0, len(tensor.data) - mutation[1])]
    elif kind == "data_add":
        tensor.data = tensor.data + mutation[1]
    elif kind == "value":
        arr = np.frombuffer(tensor.data, np.float32).copy() if len(tensor.data) % 4 == 0 else None
        if arr is not None and arr.size:
            arr[mutation[1] % arr.size] = mutation[2]
            tensor.data = arr.tobytes()
    elif kind == "as_float64" and tensor.dtype == 1 and len(tensor.data) % 4 == 0:
        codec.encode(np.frombuffer(tensor.data, np.float32).astype(np.float64).reshape(-1), tensor)


def varint(value: int) -> bytes:
    """Protobuf's base-128 varint encoding of a non-negative int."""
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def episode_fields(env_id: str) -> dict[str, tuple[int, ...]]:
    """The shape of every tensor of an `env_id` Episode, from the contract (docs/design.md §7)."""
    spec = env_spec(env_id)
    t = spec.episode_steps
    return {
        "observation": (t + 1, spec.obs_dim),
        "achieved_goal": (t + 1, spec.goal_dim),
        "desired_goal": (t, spec.goal_dim),
        "action": (t, spec.act_dim),
        "is_success": (t,),
    }


def oracle_episode(payload: bytes, key_actor: str, max_bytes: int, env_id: str = "FetchReach-v4") -> str | None:
    """The rejection reason a replay of `env_id` episodes must give, or None if the episode is
    valid. Written from the contract (docs/design.md §7, the replay README), independently of
    the replay's code."""
    fields = episode_fields(env_id)
    if len(payload) > max_bytes:
        return "oversized"
    try:
        ep = Episode.FromString(payload)
    except Exception:
        return "unparsable"
    if ep.actor_id != key_actor:
        return "actor_mismatch"
    if ep.env_id not in ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4"):
        return "unknown_env"
    if ep.env_id != env_id:
        return "wrong_env"
    for name, shape in fields.items():
        tensor = getattr(ep, name)
        if tensor.dtype not in range(1, 7):
            return "bad_dtype"
        if tensor.dtype != 1:
            return "bad_dtype"
        if any(d < 0 for d in tensor.shape):
            return "bad_shape"
        if tuple(tensor.shape) != shape:
            return "bad_shape"
        if len(tensor.data) != 4 * math.prod(shape):
            return "bad_size"
        if not np.isfinite(np.frombuffer(tensor.data, np.float32)).all():
            return "non_finite"
    success = np.frombuffer(ep.is_success.data, np.float32)
    if not np.isin(success, (0.0, 1.0)).all():
        return "bad_value"
    return None


# -- actor weights: a hand-built FetchReach expert --------------------------------------


_REACH = env_spec("FetchReach-v4")
CENTRE = np.array([1.3, 0.75, 0.55], np.float32)
SCALE = 0.2
"""The expert's normalisers: FetchReach positions are CENTRE + SCALE * (normalised value)."""


def normalizer_state(mean: np.ndarray, std: np.ndarray, clip: float = 5.0) -> NormalizerState:
    """A NormalizerState message of these statistics."""
    state = NormalizerState(count=100, clip=clip)
    codec.encode(np.asarray(mean, np.float32), state.mean)
    codec.encode(np.asarray(std, np.float32), state.std)
    return state


def expert_actor(gain: float = 10.0) -> Actor:
    """A hand-built FetchReach policy tanh(gain * (goal - gripper)), written as the ReLU MLP the
    learner would send, behind the normalisers of `expert_weights` (so it only works if the
    actor applies them as the learner does)."""
    import torch

    from d2sr.core.networks import Actor

    actor = Actor(_REACH.obs_dim, _REACH.goal_dim, _REACH.act_dim, (6, 6))
    first, second, out = actor.net[0], actor.net[2], actor.net[4]
    w1 = torch.zeros(6, _REACH.obs_dim + _REACH.goal_dim)
    b1 = torch.zeros(6)
    for i in range(3):
        # z_i = goal_i - grip_i = SCALE * goal_n_i + CENTRE_i - (SCALE * obs_n_i + CENTRE_i)
        for sign, row in ((1.0, i), (-1.0, 3 + i)):
            w1[row, _REACH.obs_dim + i] = sign * gain * SCALE
            w1[row, i] = -sign * gain * SCALE
            b1[row] = 0.0
    w3 = torch.zeros(_REACH.act_dim, 6)
    for i in range(3):
        w3[i, i], w3[i, 3 + i] = 1.0, -1.0
    with torch.no_grad():
        first.weight.copy_(w1)
        first.bias.copy_(b1)
        second.weight.copy_(torch.eye(6))
        second.bias.zero_()
        out.weight.copy_(w3)
        out.bias.zero_()
    return actor


def expert_weights(
    run: str, version: int, *, actor: Actor | None = None, env_id: str = "FetchReach-v4"
) -> PolicyWeights:
    """PolicyWeights of `actor` (by default expert_actor()) behind normalisers that map FetchReach
    positions around CENTRE by SCALE."""
    from d2sr.core.networks import actor_to_proto

    spec = env_spec(env_id)
    weights = PolicyWeights(run=run, env_id=env_id, version=version, phase=DENSE, updates=version * 10)
    actor_to_proto(actor if actor is not None else expert_actor(), weights)
    obs_mean = np.zeros(spec.obs_dim, np.float32)
    obs_std = np.ones(spec.obs_dim, np.float32)
    obs_mean[:3], obs_std[:3] = CENTRE, SCALE
    weights.observation_normalizer.CopyFrom(normalizer_state(obs_mean, obs_std))
    weights.goal_normalizer.CopyFrom(normalizer_state(CENTRE, np.full(3, SCALE, np.float32)))
    return weights


def expert_action(observation: np.ndarray, goal: np.ndarray, gain: float = 10.0) -> np.ndarray:
    """What expert_weights must make the actor do: tanh(gain * (goal - gripper)), gripper 0."""
    out = np.zeros((*np.shape(goal)[:-1], 4), np.float32)
    out[..., :3] = np.tanh(gain * (goal - observation[..., :3]))
    return out


# -- the benchmarks' yardstick ------------------------------------------------------------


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


def wait_for_queryable(session: zenoh.Session, key: str, timeout_s: float = 30.0) -> None:
    """Wait until `session` routes a query on `key` to some queryable.

    A service declares its queryables and then logs that it is ready, but the declaration reaches
    another session (the tests' hub) a moment later, under load much later. A query sent before it
    arrives matches nothing and ends at once without a reply, which `query_one` reports as "no
    answer within N s" although nobody waited: wait for the route before the first query."""
    querier = session.declare_querier(key)
    try:
        wait_until(lambda: querier.matching_status.matching, timeout_s, f"a queryable on {key}", interval_s=0.01)
    finally:
        querier.undeclare()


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


def run_d2sr(*args: str, timeout: float = 600, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """`d2sr ARGS` in a subprocess, output captured."""
    return subprocess.run([str(BIN / "d2sr"), *args], capture_output=True, text=True, timeout=timeout, env=env)


def tiny_experiment_args(tmp_path: Path, *extra: str) -> list[str]:
    """`d2sr experiment` options for a tiny FetchReach experiment in `tmp_path` (TINY settings)."""
    settings = tmp_path / "tiny.toml"
    settings.write_text(TINY)
    return ["--env", "FetchReach-v4", "--epochs", "2", "--switch-epoch", "1", "--actors", "1",
            "--runs-dir", str(tmp_path), "--config", str(settings), "--no-multicast", *extra]  # fmt: skip


# -- a trained run without training -----------------------------------------------------------


def _normalizer_state(mean: np.ndarray, std: np.ndarray, count: int = 1000) -> dict:
    """A learner Normalizer state dict whose statistics are `mean` and `std`."""
    mean, std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    return {"sum": count * mean, "sumsq": count * (std**2 + mean**2), "count": count, "eps": 0.01, "clip": 5.0}


def fake_run(run_dir: Path, env_id: str = "FetchReach-v4", obs_noise: float = 0.0) -> Path:
    """A run directory with a checkpoint.pt in the learner's layout (the keys evaluate reads) and
    config.yaml: for FetchReach, support's hand-built expert behind its normalisers (so episodes
    succeed); otherwise a random paper-sized (3 x 256) actor."""
    import torch

    from d2sr.core.networks import Actor
    from d2sr.learner import checkpoint

    spec = ENVS[env_id]
    run_dir.mkdir(parents=True, exist_ok=True)
    obs_mean, obs_std = np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
    goal_mean, goal_std = np.zeros(spec.goal_dim), np.ones(spec.goal_dim)
    if env_id == "FetchReach-v4":
        actor = expert_actor()
        obs_mean[:3], obs_std[:3], goal_mean[:], goal_std[:] = CENTRE, SCALE, CENTRE, SCALE
    else:
        torch.manual_seed(0)
        actor = Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256))
    state = {
        "method": "d2sr",
        "env_id": env_id,
        "config": {"run": "fake", "hidden_sizes": list(actor.hidden_sizes)},
        "td3": {"actor": actor.state_dict(), "critic1": {}},
        "obs_norm": _normalizer_state(obs_mean, obs_std),
        "goal_norm": _normalizer_state(goal_mean, goal_std),
        "progress": {"epoch": 7, "env_steps": 17500, "weights_version": 12, "phase": 2},
    }
    checkpoint.save(checkpoint.path_in(run_dir), state)
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"actor": {"obs_noise": obs_noise}}))
    return run_dir
