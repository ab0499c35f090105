"""`make gpu-check` (issue 37): what has to hold before a run is trusted on a GPU, on this machine,
in at most ten minutes on one GPU. One line per check (PASS/FAIL and what it measured), then a
summary; exit 1 if any check failed, 0 otherwise. Without a CUDA device it says so in one line
and exits 0.

    .venv/bin/python tools/gpu_check.py                      # cuda:0 and the last GPU
    .venv/bin/python tools/gpu_check.py --device cuda:1      # one device
    .venv/bin/python tools/gpu_check.py --device cpu --checks placement timing   # the logic, on the CPU
    make gpu-check ARGS="--checks train train-contexts"

Checks on each device (`--device`; default: the first and the last visible CUDA device):

- placement: every field of a batch staged as the learner stages it (`BatchStager`), every
  parameter, buffer and gradient of the six networks and every tensor of both optimizers' state
  is on the device after updates.
- agreement: the device against the CPU, same seed, same batches, 20 updates with the target-policy
  noise off (`target_noise` 0; exploration noise is the actors', never in an update): the actor's
  actions and the critics' and targets' values on a held-out batch agree within --tolerance.
- sync (CUDA): `torch.cuda.set_sync_debug_mode("error")` around one `TD3.update`, and apart
  around one batch staged (`BatchStager`) and one `EpochStats.add` of the update's statistics; a
  sync fails the check, naming the call, and a second pass in "warn" mode over one update of each
  kind (critic only, with the actor step) lists every syncing line.
- checkpoint: saved with `d2sr.core.checkpoint.save` on one device, read with `checkpoint.load`
  and loaded on the other as the learner's start-up does (networks, optimizers, normalisers, RNG):
  device -> CPU and CPU -> device, the same outputs, and after one more update on both, the same.
- weights: the actor as `Learner.publish_weights` serialises it (`PolicyWeights`, normalisers
  inside), parsed by an actor worker's `load_weights` on the CPU: every tensor bit-equal to the
  device's, the normalisers equal, the worker's actions equal to the device's within --tolerance.
- timing: ms per update (normaliser update, `BatchStager`, `TD3.update`, as the learner's
  `train_step`) and, with torch.profiler, the CUDA kernels (and memcpy/memset) of one critic-only
  update and one with the actor step, at each of --timing-batch-sizes (on the CPU: the aten op calls).

Checks run once, on the last device (CUDA only):

- resume: a checkpoint written on the last GPU, resumed by a subprocess that sees one GPU
  (`CUDA_VISIBLE_DEVICES` = the first GPU): same outputs before and after one update.
- bench-update, bench-learner: `tests/bench/test_bench_update.py::test_update_variants_cuda` and
  `tests/bench/test_bench_learner.py::test_bench_learner_fed_by_remote_replay_vs_bare_loop`. Neither
  takes a device option: the first runs on `cuda`, the second on `cuda` whenever torch sees one, so
  both run in a subprocess whose `CUDA_VISIBLE_DEVICES` is the last GPU alone.
- train: `d2sr train --device LAST --env FetchReach-v4 --epochs 3 --switch-epoch 2` (the paper's
  batch 2048 and 3 x 256, --train-episodes-per-epoch episodes per epoch), its `updates_per_s` and
  `wait_share` per epoch read from the run's metrics.csv.
- train-contexts: `nvidia-smi --query-compute-apps=pid,gpu_uuid --format=csv` polled every second
  during that run: the contexts that appeared must all be on the last GPU.
- evaluate-cpu, export-cpu: `d2sr evaluate RUN --episodes 5 --out ...` and `d2sr export RUN` of the
  CUDA-trained run, with `CUDA_VISIBLE_DEVICES=""`.

Every check runs whatever the others did: a failing one is reported with its message, never raised.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import dataclasses
import importlib.util
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from d2sr.core import checkpoint, devices
from d2sr.core.config import ConfigError, LearnerConfig, parse_command
from d2sr.core.envs import ENVS, EnvSpec, env_spec
from d2sr.core.methods import DENSE
from d2sr.core.networks import actor_to_proto
from d2sr.core.normalizer import Normalizer
from d2sr.core.python_logging import one_line
from d2sr.core.target_clip import TargetClip
from d2sr.learner import resume_state
from d2sr.learner.reporting import EpochStats
from d2sr.learner.td3 import TD3, Batch, BatchStager, TD3Params
from d2sr.v1.learner_pb2 import PolicyWeights

REPO = Path(__file__).resolve().parent.parent
NO_CUDA = "gpu-check: no CUDA device here (torch.cuda.is_available() is False); nothing checked"
RUN = "gpu-check"
"""The run name the weights check's PolicyWeights carry."""
NETWORKS = ("actor", "critic1", "critic2", "target_actor", "target_critic1", "target_critic2")
OPTIMIZERS = ("actor_opt", "critic_opt")
BENCH_UPDATE = "tests/bench/test_bench_update.py::test_update_variants_cuda"
BENCH_LEARNER = "tests/bench/test_bench_learner.py::test_bench_learner_fed_by_remote_replay_vs_bare_loop"

log = logging.getLogger("d2sr.gpu_check")

CheckName = Literal[
    "placement",
    "agreement",
    "sync",
    "checkpoint",
    "weights",
    "timing",
    "resume",
    "bench-update",
    "bench-learner",
    "train",
    "train-contexts",
    "evaluate-cpu",
    "export-cpu",
]
Raw = dict[str, np.ndarray]
Outcome = tuple[bool, str]
"""What a check returns: passed, and its figures (or why it failed)."""


@dataclass
class GpuCheckConfig:
    """Check this machine's GPUs for d2sr: placement, CUDA/CPU agreement, host syncs, checkpoints
    across devices, the weights broadcast, update cost, benchmarks and a short CUDA training run.
    One line per check, then a summary; exit 1 if any failed. Without CUDA: one line, exit 0."""

    device: tuple[str, ...] = ()
    """Devices to check (cpu, cuda, cuda:N). Default: the first and the last visible CUDA device.
    The checks that run once (resume, benches, train, ...) use the last one given."""
    checks: tuple[CheckName, ...] = ()
    """Run only these checks (default: all)."""
    env: str = "FetchPush-v4"
    """Env whose observation, goal and action sizes the in-process checks use."""
    hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """Network widths of the in-process checks (the paper's 3 x 256)."""
    batch_size: int = 256
    """Batch size of the placement, agreement, sync, checkpoint, weights and resume checks."""
    updates: int = 20
    """Updates of the agreement check."""
    tolerance: float = 1e-3
    """Largest difference allowed between devices: actions absolute, Q values relative to max(1, |Q|)."""
    timing_batch_sizes: tuple[int, ...] = (256, 2048)
    """Batch sizes of the timing check."""
    timing_s: float = 1.0
    """Seconds of updates timed per batch size (at least 4 updates)."""
    seed: int = 0
    """Torch and numpy seed of the networks and batches."""
    train_env: str = "FetchReach-v4"
    """Env of the train check's `d2sr train`."""
    train_epochs: int = 3
    """Epochs of the train check (it switches after the one before the last)."""
    train_episodes_per_epoch: int = 20
    """Episodes per epoch of the train check (`--set learner.episodes_per_epoch`)."""
    train_set: tuple[str, ...] = ()
    """More `--set TABLE.KEY=VALUE` settings of the train check's run (e.g. learner.batch_size=256)."""
    train_timeout_s: float = 360.0
    """Longest the train check's run may take."""
    bench_timeout_s: float = 300.0
    """Longest each benchmark may take."""
    eval_episodes: int = 5
    """Episodes of the evaluate-cpu check."""
    budget_s: float = 600.0
    """Wall-time budget of the whole check: subprocesses get at most what is left, and a check
    that would start after it is spent fails as not run."""
    torch_threads: int | None = None
    """Torch threads of the in-process checks (default: the cores less one, as `d2sr train` gives
    its learner; on 2 cores a second thread is many times slower beside anything else running)."""
    work_dir: Path | None = None
    """Where checkpoints, the trained run and the benchmark logs go (default: a new temporary
    directory, kept and named in the summary)."""
    log_level: Literal["debug", "info", "warning", "error"] = "warning"
    """Logging level of the diagnostics (stderr)."""

    def validate(self) -> None:
        for name in self.device:
            try:
                devices.check_name(name)
            except devices.DeviceError as err:
                raise ConfigError(str(err)) from None
        for env in (self.env, self.train_env):
            if env not in ENVS:
                raise ConfigError(f"unknown env {env!r}; supported: {', '.join(ENVS)}")
        sizes = (*self.hidden_sizes, self.batch_size, *self.timing_batch_sizes, self.updates, self.train_epochs)
        if not self.hidden_sizes or min(sizes) < 1 or self.train_episodes_per_epoch < 1 or self.eval_episodes < 1:
            raise ConfigError("sizes, updates, epochs and episodes must be at least 1")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ConfigError("--torch-threads must be at least 1")
        if not self.tolerance > 0 or not self.timing_s > 0 or not self.budget_s > 0:
            raise ConfigError("--tolerance, --timing-s and --budget-s must be > 0")


# --- the agent: TD3 and its normalisers, as the learner holds them ------------------------------


@dataclass
class Agent:
    td3: TD3
    obs_norm: Normalizer
    goal_norm: Normalizer
    stager: BatchStager = dataclasses.field(init=False)
    """Its batches' way to the device, one for the agent as the learner keeps one."""

    def __post_init__(self) -> None:
        self.stager = BatchStager(self.td3.device)

    @property
    def device(self) -> torch.device:
        return self.td3.device

    def batch(self, raw: Raw) -> Batch:
        return self.stager(**raw, obs_norm=self.obs_norm, goal_norm=self.goal_norm)

    def step(self, raw: Raw) -> dict[str, torch.Tensor]:
        """One update as the learner's `train_step` does it: normalisers, batch, `TD3.update`."""
        self.obs_norm.update(raw["obs"])
        self.goal_norm.update(raw["goal"])
        return self.td3.update(self.batch(raw))

    @torch.no_grad()
    def outputs(self, probe: Raw) -> dict[str, np.ndarray]:
        """Every network's output on `probe` (normalised with the current statistics, not updated)."""
        b, t = self.batch(probe), self.td3
        next_action = t.target_actor(b.next_obs, b.goal)
        values = {
            "action": t.actor(b.obs, b.goal),
            "q1": t.critic1(b.obs, b.goal, b.action),
            "q2": t.critic2(b.obs, b.goal, b.action),
            "target_action": next_action,
            "target_q1": t.target_critic1(b.next_obs, b.goal, next_action),
            "target_q2": t.target_critic2(b.next_obs, b.goal, next_action),
        }
        return {name: value.cpu().numpy() for name, value in values.items()}


def paper_params() -> TD3Params:
    """The learner's TD3 settings (the paper's)."""
    return TD3Params.of(LearnerConfig())


def noise_free_params() -> TD3Params:
    """The paper's settings with the target-policy smoothing noise off: the same maths on every device."""
    return dataclasses.replace(paper_params(), target_noise=0.0)


def new_agent(spec: EnvSpec, hidden_sizes: tuple[int, ...], params: TD3Params, device: str, seed: int) -> Agent:
    """A fresh agent: networks from `seed` (built on the CPU, then moved: the same start on every device)."""
    torch.manual_seed(seed)
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, hidden_sizes, params, device)
    learner = LearnerConfig()
    return Agent(
        td3,
        Normalizer(spec.obs_dim, learner.norm_eps, learner.norm_clip),
        Normalizer(spec.goal_dim, learner.norm_eps, learner.norm_clip),
    )


def learner_state(agent: Agent, meta: dict[str, Any]) -> dict[str, Any]:
    """The parts of the learner's checkpoint (`Learner.save_checkpoint`) a resume loads, and `meta`."""
    return {
        "td3": agent.td3.state_dict(),
        "obs_norm": agent.obs_norm.state_dict(),
        "goal_norm": agent.goal_norm.state_dict(),
        "rng": resume_state.rng_state(agent.device),
        "gpu_check": meta,
    }


def load_agent(
    spec: EnvSpec, hidden_sizes: tuple[int, ...], params: TD3Params, state: dict[str, Any], device: str, seed: int
) -> Agent:
    """An agent on `device` from a checkpoint's state, in the order of the learner's start-up
    (`startup.build`): seeded networks on the device, then the saved networks and optimizers, the
    normalisers, and the RNG states."""
    agent = new_agent(spec, hidden_sizes, params, device, seed)
    agent.td3.load_state_dict(state["td3"])
    agent.obs_norm.load_state_dict(state["obs_norm"])
    agent.goal_norm.load_state_dict(state["goal_norm"])
    resume_state.set_rng_state(state["rng"], agent.device)
    return agent


def raw_batches(spec: EnvSpec, batch_size: int, count: int, seed: int) -> list[Raw]:
    """Synthetic replay batches of the env's sizes: r3-range dense rewards, each row's TD target
    clipped to the dense return range as the learner does by default."""
    rng = np.random.default_rng(seed)
    low, high = TargetClip.of("reward", "r3", LearnerConfig().gamma).bounds(np.full(batch_size, DENSE))
    f = np.float32
    return [
        {
            "obs": rng.normal(size=(batch_size, spec.obs_dim)).astype(f),
            "goal": rng.normal(size=(batch_size, spec.goal_dim)).astype(f),
            "action": rng.uniform(-1, 1, size=(batch_size, spec.act_dim)).astype(f),
            "reward": rng.uniform(0, 2, size=batch_size).astype(f),
            "next_obs": rng.normal(size=(batch_size, spec.obs_dim)).astype(f),
            "target_low": low,
            "target_high": high,
        }
        for _ in range(count)
    ]


def worst_difference(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> tuple[float, str]:
    """The largest |got - want| over all outputs, each relative to max(1, max |want|), and its output."""
    diffs = {
        name: float(np.max(np.abs(got[name] - want[name]))) / max(1.0, float(np.max(np.abs(want[name]))))
        for name in want
    }
    name = max(diffs, key=lambda k: diffs[k])
    return diffs[name], name


def parameter_difference(a: Agent, b: Agent) -> float:
    """The largest |a - b| over every parameter of the six networks."""
    return max(
        float((p.detach().cpu() - q.detach().cpu()).abs().max())
        for name in NETWORKS
        for p, q in zip(getattr(a.td3, name).parameters(), getattr(b.td3, name).parameters(), strict=True)
    )


def tensors_of(agent: Agent) -> Iterator[tuple[str, torch.Tensor]]:
    """(name, tensor) of every parameter, buffer, gradient and optimizer state tensor of `agent`."""
    for net in NETWORKS:
        module = getattr(agent.td3, net)
        for name, p in module.named_parameters():
            yield f"{net}.{name}", p
            if p.grad is not None:
                yield f"{net}.{name}.grad", p.grad
        for name, buf in module.named_buffers():
            yield f"{net}.{name}", buf
    for opt in OPTIMIZERS:
        for i, state in enumerate(getattr(agent.td3, opt).state.values()):
            for key, value in state.items():
                if isinstance(value, torch.Tensor):
                    yield f"{opt}.state[{i}].{key}", value


def normal_device(name: str | torch.device) -> torch.device:
    """`cuda` as `cuda:N` (the current device), so that devices compare equal to tensors' own."""
    device = torch.device(name)
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", torch.cuda.current_device())
    return device


def sync(device: str | torch.device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


# --- the context the checks share ----------------------------------------------------------------


@dataclass
class TrainOutcome:
    """One `d2sr train` of the train check, and what was seen while it ran."""

    run_dir: Path
    command: list[str]
    returncode: int | None
    """None: stopped at its time limit."""
    wall_s: float
    log: Path
    rows: list[dict[str, str]]
    contexts: dict[str, list[str]]
    """GPU (cuda:N, or the uuid of a GPU torch does not see) -> pids of compute contexts that
    appeared there during the run."""
    roles: dict[str, str]
    """pid -> command of the run's own processes, as far as /proc showed them."""
    polls: int
    poll_error: str | None


@dataclass
class Context:
    cfg: GpuCheckConfig
    spec: EnvSpec
    devices: tuple[str, ...]
    work_dir: Path
    deadline: float
    train_run: TrainOutcome | None = None
    """The train check's run, once started (`trained`)."""

    def left_s(self) -> float:
        return self.deadline - time.monotonic()

    def new_agent(self, device: str, params: TD3Params | None = None) -> Agent:
        return new_agent(self.spec, self.cfg.hidden_sizes, params or paper_params(), device, self.cfg.seed)

    def batches(self, count: int, salt: int, batch_size: int | None = None) -> list[Raw]:
        return raw_batches(self.spec, batch_size or self.cfg.batch_size, count, self.cfg.seed * 1000 + salt)


# --- checks on each device -------------------------------------------------------------------------


def check_placement(ctx: Context, device: str) -> Outcome:
    """Every batch field, network tensor and optimizer state tensor on `device` after updates."""
    want = normal_device(device)
    agent = ctx.new_agent(device)
    raws = ctx.batches(max(2, agent.td3.params.policy_delay), salt=1)
    off: list[str] = []
    batch = agent.batch(raws[0])
    fields = [f.name for f in dataclasses.fields(batch)]
    off += [f"batch.{name} on {getattr(batch, name).device}" for name in fields if getattr(batch, name).device != want]
    for raw in raws:  # through the policy delay: the actor optimizer has state too
        agent.step(raw)
    tensors = list(tensors_of(agent))
    off += [f"{name} on {t.device}" for name, t in tensors if t.device != want]
    state_tensors = sum(name.startswith(OPTIMIZERS) for name, _ in tensors)
    empty = [opt for opt in OPTIMIZERS if not getattr(agent.td3, opt).state]
    counted = (
        f"{len(fields)} batch fields, {len(tensors) - state_tensors} parameter/buffer/gradient tensors of "
        f"{len(NETWORKS)} networks, {state_tensors} optimizer state tensors after {len(raws)} updates"
    )
    if empty:
        return False, f"{counted}; no optimizer state in {', '.join(empty)}"
    if off:
        return False, f"{counted}; {len(off)} not on {want}: {', '.join(off[:5])}{' ...' if len(off) > 5 else ''}"
    return True, f"{counted}: all on {want}"


def check_agreement(ctx: Context, device: str) -> Outcome:
    """`device` against the CPU after `updates` noise-free updates from the same start on the same batches."""
    params = noise_free_params()
    ref, dev = ctx.new_agent("cpu", params), ctx.new_agent(device, params)
    start = parameter_difference(ref, dev)
    last_ref: dict[str, float] = {}
    last_dev: dict[str, float] = {}
    for raw in ctx.batches(ctx.cfg.updates, salt=2):
        last_ref, last_dev = ref.step(raw), dev.step(raw)
    probe = ctx.batches(1, salt=3)[0]
    diff, where = worst_difference(dev.outputs(probe), ref.outputs(probe))
    params_diff = parameter_difference(ref, dev)
    loss_dev, loss_ref = float(last_dev["critic_loss"]), float(last_ref["critic_loss"])
    ok = start == 0.0 and diff <= ctx.cfg.tolerance
    return ok, (
        f"after {ctx.cfg.updates} noise-free updates at B={ctx.cfg.batch_size}: outputs max |{device} - cpu| "
        f"{diff:.2e} ({where}; <= {ctx.cfg.tolerance:g}), parameters {params_diff:.2e}, last critic loss "
        f"{loss_dev:.6g} vs {loss_ref:.6g}; at the start the parameters differed by {start:.1e}"
    )


def _is_ours(filename: str) -> bool:
    path = Path(filename).resolve()
    return any(path.is_relative_to(REPO / part) for part in ("services", "src"))


def _where(frame: traceback.FrameSummary) -> str:
    path = Path(frame.filename)
    shown = path.relative_to(REPO) if path.resolve().is_relative_to(REPO) else Path(*path.parts[-2:])
    code = " ".join((frame.line or "").split())
    return f"{shown}:{frame.lineno}" + (f" in {frame.name}" if frame.name else "") + (f": {code[:90]}" if code else "")


def call_site(frames: list[traceback.FrameSummary]) -> str:
    """The line that raised (the innermost frame), and the project's innermost line if that is elsewhere."""
    inner = frames[-1]
    own = next((f for f in reversed(frames) if _is_ours(f.filename)), None)
    text = _where(inner)
    return text if own is None or own is inner else f"{text} (from {_where(own)})"


def first_sync(fn: Callable[[], Any]) -> tuple[str | None, Any]:
    """Run `fn` with CUDA sync debugging set to "error": (None, its result), or (the syncing call, None)."""
    torch.cuda.set_sync_debug_mode("error")
    try:
        return None, fn()
    except RuntimeError as err:
        if "synchroniz" not in str(err).lower():
            raise
        return call_site(traceback.extract_tb(err.__traceback__)), None
    finally:
        torch.cuda.set_sync_debug_mode("default")


def sync_warnings(fn: Callable[[], Any]) -> collections.Counter[str]:
    """Run `fn` with CUDA sync debugging set to "warn": how many syncs each line made."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return collections.Counter(
        _where(traceback.FrameSummary(w.filename, w.lineno, "", line=None))
        for w in caught
        if "synchroniz" in str(w.message).lower()
    )


def check_sync(ctx: Context, device: str) -> Outcome:
    """No host sync inside one update (CUDA): set_sync_debug_mode("error") around the batch's
    staging, TD3.update and the epoch's sums of its statistics (the learner's per-update path)."""
    agent = ctx.new_agent(device)
    raws = ctx.batches(3 + agent.td3.params.policy_delay, salt=4)
    for raw in raws[:2]:  # warm-up outside the probe: cuBLAS handles, allocator pools, pinned buffers
        agent.step(raw)
    sync(device)
    agent.obs_norm.update(raws[2]["obs"])
    agent.goal_norm.update(raws[2]["goal"])
    batch_site, batch = first_sync(lambda: agent.batch(raws[2]))
    if batch is None:
        batch = agent.batch(raws[2])
    update_site, metrics = first_sync(lambda: agent.td3.update(batch))
    if metrics is None:
        metrics = agent.td3.update(agent.batch(raws[2]))
    stats = EpochStats(0.0, 0)
    stats.add(metrics)  # its first sums allocated outside the probe
    stats_site, _ = first_sync(lambda: stats.add(metrics))
    sync(device)
    parts = [
        f"BatchStager: {'synced at ' + batch_site if batch_site else 'no sync'}",
        f"TD3.update: {'synced at ' + update_site if update_site else 'no sync'}",
        f"EpochStats.add: {'synced at ' + stats_site if stats_site else 'no sync'}",
    ]
    if update_site:
        delay = agent.td3.params.policy_delay
        rest = raws[3 : 3 + delay]
        counts = sync_warnings(lambda: [agent.td3.update(agent.batch(raw)) for raw in rest])
        listed = ", ".join(f"{where} x{n}" for where, n in counts.most_common())
        parts.append(
            f"warn mode, {delay} updates (one with the actor step, its staging included): "
            f"{sum(counts.values())} syncs: {listed or 'none seen'}"
        )
    return not batch_site and not update_site and not stats_site, "; ".join(parts)


def check_checkpoint(ctx: Context, device: str) -> Outcome:
    """Saved on one device, loaded on the other (device -> cpu, cpu -> device): the same outputs."""
    params = noise_free_params()
    directions = [(device, "cpu"), ("cpu", device)] if devices.is_cuda(device) else [(device, device)]
    probe, more = ctx.batches(2, salt=5)
    parts, ok = [], True
    for src, dst in directions:
        saved = ctx.new_agent(src, params)
        for raw in ctx.batches(4, salt=6):
            saved.step(raw)
        path = ctx.work_dir / f"checkpoint-{src}-to-{dst}.pt".replace(":", "")
        checkpoint.save(path, learner_state(saved, {"device": src}))
        state = checkpoint.load(path)
        loaded = load_agent(ctx.spec, ctx.cfg.hidden_sizes, params, state, dst, ctx.cfg.seed)
        want = normal_device(dst)
        off = [name for name, t in tensors_of(loaded) if t.device != want]
        at_load, _ = worst_difference(loaded.outputs(probe), saved.outputs(probe))
        saved.step(more)
        loaded.step(more)
        after, where = worst_difference(loaded.outputs(probe), saved.outputs(probe))
        same_counter = loaded.td3.updates == saved.td3.updates
        ok = ok and not off and same_counter and max(at_load, after) <= ctx.cfg.tolerance
        part = f"{src} -> {dst}: outputs {at_load:.1e}, after one more update on both {after:.1e} ({where})"
        if off:
            part += f"; {len(off)} tensors not on {want}: {', '.join(off[:3])}"
        if not same_counter:
            part += f"; update counter {loaded.td3.updates}, saved {saved.td3.updates}"
        parts.append(part)
    size = path.stat().st_size
    return ok, "; ".join(parts) + f" (<= {ctx.cfg.tolerance:g}; {size / 1e6:.2f} MB checkpoint)"


def check_weights(ctx: Context, device: str) -> Outcome:
    """The actor as the learner publishes it, parsed on the CPU as a worker does: equal to the device's."""
    from d2sr.actor.policy import load_weights

    agent = ctx.new_agent(device)
    for raw in ctx.batches(2, salt=7):
        agent.step(raw)
    weights = PolicyWeights(run=RUN, env_id=ctx.spec.env_id, version=1, phase=DENSE, updates=agent.td3.updates)
    weights.published_unix_s = time.time()  # as Learner.publish_weights: stamped, then serialised
    actor_to_proto(agent.td3.actor, weights)
    weights.observation_normalizer.CopyFrom(agent.obs_norm.to_proto())
    weights.goal_normalizer.CopyFrom(agent.goal_norm.to_proto())
    payload = weights.SerializeToString()
    loaded = load_weights(payload, run=RUN, spec=ctx.spec, current_version=0)
    device_state = agent.td3.actor.state_dict()
    worker_state = loaded.actor.state_dict()
    unequal = [name for name, t in device_state.items() if not torch.equal(worker_state[name], t.detach().cpu())]
    norms_equal = all(
        np.array_equal(frozen.mean, norm.mean) and np.array_equal(frozen.std, norm.std)
        for frozen, norm in ((loaded.obs_norm, agent.obs_norm), (loaded.goal_norm, agent.goal_norm))
    )
    probe = ctx.batches(1, salt=8)[0]
    with torch.no_grad():  # the worker's path (Policy.mean_action): its normalisers, its CPU actor
        worker = loaded.actor(
            torch.from_numpy(loaded.obs_norm(probe["obs"])), torch.from_numpy(loaded.goal_norm(probe["goal"]))
        ).numpy()
    diff = float(np.max(np.abs(worker - agent.outputs(probe)["action"])))
    ok = not unequal and norms_equal and diff <= ctx.cfg.tolerance
    return ok, (
        f"{len(payload) / 1e3:.1f} kB PolicyWeights; {len(device_state) - len(unequal)} of {len(device_state)} "
        f"actor tensors bit-equal to {device}'s{' (' + ', '.join(unequal[:3]) + ' differ)' if unequal else ''}; "
        f"normalisers {'equal' if norms_equal else 'DIFFERENT'}; a worker's actions vs {device}'s max |diff| "
        f"{diff:.1e} (<= {ctx.cfg.tolerance:g})"
    )


def count_ops(events: list[Any], cuda: bool) -> tuple[int, int]:
    """(CUDA kernels, memcpy/memset) among profiler events, or on the CPU (aten op calls, 0)."""
    if not cuda:
        return sum(str(e.name).startswith("aten::") for e in events), 0
    on_device = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    copies = sum(str(e.name).lower().startswith(("memcpy", "memset")) for e in on_device)
    return len(on_device) - copies, copies


@contextlib.contextmanager
def stderr_to(path: Path) -> Iterator[None]:
    """File descriptor 2 into `path` (appended) meanwhile: the profiler's native library writes
    a few lines to stderr for every profile, between the user-facing lines."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as f:
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def profile_update(agent: Agent, raw: Raw, native_log: Path) -> dict[bool, tuple[int, int]]:
    """Profiled updates until one of each kind was seen: {with the actor step?: count_ops}."""
    from torch.profiler import ProfilerActivity, profile

    cuda = agent.device.type == "cuda"
    activities = [ProfilerActivity.CPU, *([ProfilerActivity.CUDA] if cuda else [])]
    delay = agent.td3.params.policy_delay
    seen: dict[bool, tuple[int, int]] = {}
    for _ in range(delay):
        actor_step = (agent.td3.updates + 1) % delay == 0
        with stderr_to(native_log), profile(activities=activities) as prof:
            agent.step(raw)
            sync(agent.device)
        seen.setdefault(actor_step, count_ops(list(prof.events()), cuda))
    return seen


def check_timing(ctx: Context, device: str) -> Outcome:
    """ms per update and ops per update (kernels on CUDA) at each timing batch size."""
    cuda = devices.is_cuda(device)
    parts, ok = [], True
    for batch_size in ctx.cfg.timing_batch_sizes:
        agent = ctx.new_agent(device)
        raw = ctx.batches(1, salt=9, batch_size=batch_size)[0]
        for _ in range(4):
            agent.step(raw)
        sync(device)
        start = time.perf_counter()
        for _ in range(2):
            agent.step(raw)
        sync(device)
        guess = (time.perf_counter() - start) / 2
        n = max(4, 2 * round(ctx.cfg.timing_s / max(guess, 1e-6) / 2))
        start = time.perf_counter()
        for _ in range(n):
            agent.step(raw)
        sync(device)
        ms = (time.perf_counter() - start) * 1e3 / n
        ops = profile_update(agent, raw, ctx.work_dir / "profiler.log")
        critic, actor = ops.get(False, (0, 0)), ops.get(True, (0, 0))
        if cuda:
            counted = (
                f"{critic[0]} CUDA kernels + {critic[1]} memcpy/memset (critic only), "
                f"{actor[0]} + {actor[1]} (with the actor step)"
            )
            ok = ok and critic[0] > 0 and actor[0] > 0  # none: the profiler saw no CUDA activity
        else:
            counted = f"{critic[0]} aten op calls (critic only), {actor[0]} (with the actor step)"
        parts.append(f"B={batch_size}: {ms:.2f} ms/update over {n} updates; {counted}")
    note = "" if ok else "; the profiler recorded no CUDA kernels (CUPTI unavailable?)"
    return ok, "; ".join(parts) + note


# --- checks run once, on the last device --------------------------------------------------------


def visible_id(index: int) -> str:
    """What CUDA_VISIBLE_DEVICES must hold for a child to see this process's cuda:`index` alone."""
    uuid = getattr(torch.cuda.get_device_properties(index), "uuid", None)
    if uuid is not None:
        text = str(uuid)
        return text if text.startswith(("GPU-", "MIG-")) else f"GPU-{text}"
    listed = [x.strip() for x in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if x.strip()]
    return listed[index] if index < len(listed) else str(index)


RESUME_PROBE = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("gpu_check", sys.argv[1])
module = importlib.util.module_from_spec(spec)
sys.modules["gpu_check"] = module
spec.loader.exec_module(module)
sys.exit(module.resume_probe(*sys.argv[2:]))
"""


def resume_probe(checkpoint_path: str, inputs_path: str, out_path: str) -> int:
    """In the child of the resume check: load the checkpoint on `cuda` as the learner resumes,
    write every output before and after one update, and how many GPUs this process saw."""
    state = checkpoint.load(Path(checkpoint_path))
    meta = state["gpu_check"]
    spec = env_spec(meta["env"])
    params = TD3Params(**meta["params"])
    agent = load_agent(spec, tuple(meta["hidden_sizes"]), params, state, "cuda", int(meta["seed"]))
    inputs = torch.load(inputs_path, weights_only=False)
    before = agent.outputs(inputs["probe"])
    agent.step(inputs["next"])
    after = agent.outputs(inputs["probe"])
    torch.save(
        {"before": before, "after": after, "visible": torch.cuda.device_count(), "name": torch.cuda.get_device_name()},
        out_path,
    )
    return 0


def check_resume(ctx: Context, device: str) -> Outcome:
    """A checkpoint written on `device` (the last GPU) resumed by a process that sees one GPU, the first."""
    params = noise_free_params()
    folder = ctx.work_dir / "resume"
    folder.mkdir(parents=True, exist_ok=True)
    agent = ctx.new_agent(device, params)
    for raw in ctx.batches(4, salt=10):
        agent.step(raw)
    meta = {
        "env": ctx.spec.env_id,
        "hidden_sizes": list(ctx.cfg.hidden_sizes),
        "params": dataclasses.asdict(params),
        "seed": ctx.cfg.seed,
        "device": device,
    }
    checkpoint.save(folder / "checkpoint.pt", learner_state(agent, meta))
    probe, more = ctx.batches(2, salt=11)
    torch.save({"probe": probe, "next": more}, folder / "inputs.pt")
    before = agent.outputs(probe)
    agent.step(more)
    after = agent.outputs(probe)
    seen_here = torch.cuda.device_count()
    child_sees = visible_id(0)
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": child_sees}
    command = [sys.executable, "-c", RESUME_PROBE, str(Path(__file__).resolve())]
    command += [str(folder / name) for name in ("checkpoint.pt", "inputs.pt", "outputs.pt")]
    timeout = max(10.0, min(180.0, ctx.left_s()))
    try:
        proc = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"the resuming process (CUDA_VISIBLE_DEVICES={child_sees}) took over {timeout:.0f} s"
    (folder / "probe.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        last = [line for line in proc.stderr.splitlines() if line.strip()][-1:] or ["no output"]
        return False, (
            f"checkpoint written on {device} ({seen_here} GPUs seen), the process seeing one "
            f"(CUDA_VISIBLE_DEVICES={child_sees}) could not resume it: exit {proc.returncode}: {last[0][:300]} "
            f"(log {folder / 'probe.log'})"
        )
    got = torch.load(folder / "outputs.pt", weights_only=False)
    at_load, _ = worst_difference(got["before"], before)
    later, where = worst_difference(got["after"], after)
    ok = got["visible"] == 1 and max(at_load, later) <= ctx.cfg.tolerance
    note = "; one GPU on this machine: the child sees the same one, not fewer" if seen_here == 1 else ""
    return ok, (
        f"checkpoint written on {device} ({seen_here} GPUs seen), resumed by a process seeing {got['visible']} "
        f"({got['name']}, CUDA_VISIBLE_DEVICES={child_sees}): outputs {at_load:.1e}, after one update on both "
        f"{later:.1e} ({where}; <= {ctx.cfg.tolerance:g}){note}"
    )


def run_pytest(ctx: Context, device: str, node: str, log_name: str) -> tuple[bool, str, str]:
    """A benchmark test alone, in a subprocess that sees only `device`'s GPU: (passed, output, why not)."""
    index = normal_device(device).index or 0
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": visible_id(index)}
    command = [sys.executable, "-m", "pytest", "-m", "bench", "-s", "-p", "no:cacheprovider", node]
    timeout = max(10.0, min(ctx.cfg.bench_timeout_s, ctx.left_s()))
    log_path = ctx.work_dir / log_name
    log.info("running %s with CUDA_VISIBLE_DEVICES=%s", node, env["CUDA_VISIBLE_DEVICES"])
    try:
        proc = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as err:
        out = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
        log_path.write_text(out)
        return False, out, f"over {timeout:.0f} s (log {log_path})"
    out = proc.stdout + proc.stderr
    log_path.write_text(out)
    final = ([line for line in proc.stdout.splitlines() if line.strip()] or [""])[-1]  # "=== 2 passed in 31.2s ==="
    counts = {kind: int(n) for n, kind in re.findall(r"(\d+) (passed|skipped|failed|errors?)", final)}
    if proc.returncode != 0 or not counts.get("passed") or set(counts) != {"passed"}:
        summary = ", ".join(f"{n} {kind}" for kind, n in counts.items()) or f"exit {proc.returncode}"
        return False, out, f"{summary} (log {log_path})"
    return True, out, ""


def bench_update_figures(out: str) -> str:
    """Each batch size's wall ms per update of every variant, from test_bench_update.py's tables."""
    parts: list[str] = []
    for line in out.splitlines():
        if title := re.match(r"TD3 update on .*, B = (\d+):", line):
            parts.append(f"B={title[1]}:")
        elif parts and (row := re.match(r"\s+(\S.*?)\s{2,}(\d+\.\d+)\s+(\d+\.\d+)\s", line)):
            parts.append(f"{row[1]} {row[2]} ms/update,")
    return " ".join(parts).rstrip(",").replace(", B=", "; B=")


def bench_learner_figures(out: str) -> tuple[str | None, str]:
    """(the device the learner benchmark ran on, its figures per batch size), from its output."""
    pattern = (
        r"learner batch (\d+): fed by remote replay ([\d.]+) updates/s, bare in-process loop ([\d.]+) "
        r"updates/s, ratio ([\d.]+).*?wait share ([\d.]+)"
    )
    rows = [
        f"B={b}: fed {fed} updates/s, bare {bare}, ratio {ratio}, wait share {wait}"
        for b, fed, bare, ratio, wait in re.findall(pattern, out)
    ]
    device = re.search(r"^device (\w+)", out, re.MULTILINE)
    return (device[1] if device else None), "; ".join(rows)


def check_bench_update(ctx: Context, device: str) -> Outcome:
    """test_bench_update.py's CUDA test on `device`: today's update, pinned host buffers, and no float() syncs."""
    ok, out, why = run_pytest(ctx, device, BENCH_UPDATE, "bench-update.log")
    if not ok:
        return False, f"{BENCH_UPDATE}: {why}"
    figures = bench_update_figures(out) or "no table found in its output"
    return True, f"{figures} (log {ctx.work_dir / 'bench-update.log'})"


def check_bench_learner(ctx: Context, device: str) -> Outcome:
    """test_bench_learner.py's fed-by-remote-replay test on `device`: updates/s fed and bare, wait share."""
    ok, out, why = run_pytest(ctx, device, BENCH_LEARNER, "bench-learner.log")
    if not ok:
        return False, f"{BENCH_LEARNER}: {why}"
    ran_on, figures = bench_learner_figures(out)
    if ran_on != "cuda":
        return False, f"the benchmark ran on {ran_on}, not CUDA (log {ctx.work_dir / 'bench-learner.log'})"
    return True, f"{figures or 'no figures found in its output'} (log {ctx.work_dir / 'bench-learner.log'})"


# --- the train check and what uses its run ----------------------------------------------------


def d2sr_command() -> list[str]:
    """The `d2sr` command of this interpreter's environment."""
    script = Path(sys.executable).parent / "d2sr"
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from d2sr.cli.main import cli; sys.argv[0] = 'd2sr'; cli()"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def compute_apps() -> set[tuple[str, str]]:
    """(pid, gpu uuid) of every compute context nvidia-smi lists."""
    out = subprocess.run(
        ["nvidia-smi", "--query-compute-apps=pid,gpu_uuid", "--format=csv"],
        capture_output=True,
        text=True,
        timeout=15,
        check=True,
    ).stdout
    apps = set()
    for line in out.splitlines()[1:]:  # the header: "pid, gpu_uuid"
        fields = [x.strip() for x in line.split(",")]
        if len(fields) == 2 and fields[0].isdigit():
            apps.add((fields[0], fields[1]))
    return apps


def gpu_labels() -> dict[str, str]:
    """nvidia-smi's gpu uuid (lower case, without GPU-) -> cuda:N as this process numbers them."""
    labels = {}
    for i in range(torch.cuda.device_count()):
        uuid = getattr(torch.cuda.get_device_properties(i), "uuid", None)
        if uuid is not None:
            labels[str(uuid).lower().removeprefix("gpu-")] = f"cuda:{i}"
    return labels


def process_tree(root: int) -> dict[str, str]:
    """pid -> command line (cut) of `root` and its descendants, from /proc."""
    children: dict[int, list[int]] = collections.defaultdict(list)
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rfind(")") + 2 :].split()
        children[int(fields[1])].append(int(stat.parent.name))
    tree, todo = {}, [root]
    while todo:
        pid = todo.pop()
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmd = "?"
        tree[str(pid)] = " ".join(Path(part).name if i == 0 else part for i, part in enumerate(cmd.split()[:3]))
        todo += children.get(pid, [])
    return tree


class ContextPoller(threading.Thread):
    """Polls nvidia-smi every `every_s` while a run goes on: the contexts that appeared since the start."""

    def __init__(self, root: int, baseline: set[tuple[str, str]], every_s: float = 1.0) -> None:
        super().__init__(daemon=True)
        self.root, self.baseline, self.every_s = root, baseline, every_s
        self.stopped = threading.Event()
        self.seen: set[tuple[str, str]] = set()
        self.roles: dict[str, str] = {}
        self.polls = 0
        self.error: str | None = None

    def run(self) -> None:
        while not self.stopped.is_set():
            try:
                self.seen |= compute_apps() - self.baseline
                self.polls += 1
            except (OSError, subprocess.SubprocessError) as err:
                self.error = one_line(err, 200)
            self.roles.update(process_tree(self.root))
            self.stopped.wait(self.every_s)


def run_training(ctx: Context, device: str) -> TrainOutcome:
    """The train check's `d2sr train`, with nvidia-smi polled while it runs."""
    cfg = ctx.cfg
    runs_dir = ctx.work_dir / "runs"
    name = f"gpu-check-{time.strftime('%Y%m%d-%H%M%S')}"
    command = [
        *d2sr_command(), "train", "--device", device, "--env", cfg.train_env, "--profile", "paper",
        "--epochs", str(cfg.train_epochs), "--switch-epoch", str(max(1, cfg.train_epochs - 1)),
        "--run", name, "--runs-dir", str(runs_dir), "--hub", f"tcp/127.0.0.1:{free_port()}", "--no-multicast",
        "--set", f"learner.episodes_per_epoch={cfg.train_episodes_per_epoch}", *cfg.train_set,
    ]  # fmt: skip
    log_path = ctx.work_dir / "train.log"
    try:
        baseline, smi_error = compute_apps(), None
    except (OSError, subprocess.SubprocessError) as err:
        baseline, smi_error = set(), one_line(err, 200)
    log.info("running %s", " ".join(command))
    start = time.monotonic()
    with open(log_path, "w") as out:
        proc = subprocess.Popen(command, cwd=ctx.work_dir, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        poller = ContextPoller(proc.pid, baseline)
        if smi_error is None:
            poller.start()
        returncode: int | None = None
        try:
            returncode = proc.wait(timeout=max(10.0, min(cfg.train_timeout_s, ctx.left_s())))
        except subprocess.TimeoutExpired:
            log.warning("d2sr train over its time limit: stopping it")
        finally:
            if proc.poll() is None:  # our own child's process group: the run and its services
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            poller.stopped.set()
            if poller.is_alive():
                poller.join(timeout=20)
    wall_s = time.monotonic() - start
    run_dir = runs_dir / name
    rows: list[dict[str, str]] = []
    if (run_dir / "metrics.csv").is_file():
        with open(run_dir / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    labels = gpu_labels()
    contexts: dict[str, list[str]] = collections.defaultdict(list)
    for pid, uuid in sorted(poller.seen):
        key = uuid.lower().removeprefix("gpu-")
        contexts[labels.get(key, f"{uuid} (a GPU torch does not see here)")].append(pid)
    return TrainOutcome(
        run_dir=run_dir,
        command=command,
        returncode=returncode,
        wall_s=wall_s,
        log=log_path,
        rows=rows,
        contexts=dict(contexts),
        roles=poller.roles,
        polls=poller.polls,
        poll_error=smi_error or poller.error,
    )


def trained(ctx: Context, device: str) -> TrainOutcome:
    """The train check's run, started on first use."""
    if ctx.train_run is None:
        ctx.train_run = run_training(ctx, device)
    return ctx.train_run


def _column(rows: list[dict[str, str]], name: str, fmt: str) -> str:
    values = []
    for row in rows:
        try:
            values.append(format(float(row[name]), fmt))
        except (KeyError, ValueError):
            values.append("?")
    return ", ".join(values)


def _tail(path: Path, lines: int = 1) -> str:
    try:
        text = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return ""
    return " | ".join(text[-lines:])[:300]


def check_train(ctx: Context, device: str) -> Outcome:
    """A short FetchReach `d2sr train --device LAST`: it ends, every epoch's row is written."""
    run = trained(ctx, device)
    epochs = ctx.cfg.train_epochs
    if run.returncode is None:
        return False, f"d2sr train stopped after {run.wall_s:.0f} s, {len(run.rows)} of {epochs} epochs (log {run.log})"
    if run.returncode != 0 or len(run.rows) != epochs:
        return False, (
            f"d2sr train exit {run.returncode} after {run.wall_s:.0f} s, {len(run.rows)} of {epochs} epochs: "
            f"{_tail(run.log)} (log {run.log})"
        )
    last = run.rows[-1]
    return True, (
        f"{ctx.cfg.train_env}, {epochs} epochs of {ctx.cfg.train_episodes_per_epoch} episodes on {device} in "
        f"{run.wall_s:.0f} s; updates_per_s per epoch {_column(run.rows, 'updates_per_s', '.1f')}; wait_share "
        f"{_column(run.rows, 'wait_share', '.3f')}; test success {_column(run.rows, 'test_success', '.2f')}; "
        f"phase at the end {last.get('phase', '?')}, resets {last.get('resets', '?')} (run {run.run_dir})"
    )


def check_train_contexts(ctx: Context, device: str) -> Outcome:
    """During the train check's run, new CUDA contexts on the last GPU only (nvidia-smi)."""
    run = trained(ctx, device)
    if run.poll_error is not None and run.polls == 0:
        return False, f"nvidia-smi could not be polled: {run.poll_error}"
    want = str(normal_device(device))
    ours = set(run.roles)

    def named(pids: list[str]) -> str:
        return ", ".join(f"{pid} ({run.roles[pid]})" if pid in ours else pid for pid in pids)

    seen = "; ".join(f"{gpu}: {named(pids)}" for gpu, pids in sorted(run.contexts.items())) or "none"
    elsewhere = [gpu for gpu in run.contexts if gpu != want]
    ok = want in run.contexts and not elsewhere
    why = ""
    if want not in run.contexts:
        why = f"; no context on {want} was listed (in a container nvidia-smi may not list processes)"
    elif elsewhere:
        why = f"; contexts on {', '.join(elsewhere)} too"
    return ok, f"{run.polls} polls during the run, contexts new since its start: {seen}{why}"


def check_evaluate_cpu(ctx: Context, device: str) -> Outcome:
    """`d2sr evaluate` of the CUDA-trained run with CUDA hidden."""
    run = trained(ctx, device)
    if run.returncode != 0:
        return False, "no CUDA-trained run to evaluate: the train check failed"
    out = ctx.work_dir / "evaluation-cpu.json"
    command = [*d2sr_command(), "evaluate", str(run.run_dir), "--episodes", str(ctx.cfg.eval_episodes)]
    command += ["--out", str(out), "--overwrite"]
    proc = _run_without_cuda(ctx, command)
    if proc.returncode != 0 or not out.is_file():
        return False, f"exit {proc.returncode}: {(proc.stderr or proc.stdout).strip()[-300:]}"
    result = json.loads(out.read_text())
    return True, (
        f"CUDA_VISIBLE_DEVICES='': {result.get('episodes')} episodes, success {result.get('success_rate')} "
        f"(the {ctx.cfg.train_epochs}-epoch run's; not held to a bar), written to {out}"
    )


def check_export_cpu(ctx: Context, device: str) -> Outcome:
    """`d2sr export` of the CUDA-trained run with CUDA hidden (ONNX where its packages are installed)."""
    run = trained(ctx, device)
    if run.returncode != 0:
        return False, "no CUDA-trained run to export: the train check failed"
    onnx = all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime", "onnxscript"))
    fmt, suffix = ("onnx", ".onnx") if onnx else ("torchscript", ".ts.pt")
    out = ctx.work_dir / f"policy{suffix}"
    proc = _run_without_cuda(ctx, [*d2sr_command(), "export", str(run.run_dir), "--format", fmt, "--out", str(out)])
    if proc.returncode != 0:
        return False, f"--format {fmt}: exit {proc.returncode}: {(proc.stderr or proc.stdout).strip()[-300:]}"
    return True, f"CUDA_VISIBLE_DEVICES='', --format {fmt}: {proc.stdout.strip().splitlines()[-1]}"


def _run_without_cuda(ctx: Context, command: list[str]) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    timeout = max(10.0, min(300.0, ctx.left_s()))
    log.info("running %s with CUDA hidden", " ".join(command))
    return subprocess.run(command, env=env, cwd=ctx.work_dir, capture_output=True, text=True, timeout=timeout)


# --- the runner ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Check:
    name: CheckName
    run: Callable[[Context, str], Outcome]
    per_device: bool
    """Run on every device; otherwise once, on the last."""
    cuda_only: bool


CHECKS: tuple[Check, ...] = (
    Check("placement", check_placement, per_device=True, cuda_only=False),
    Check("agreement", check_agreement, per_device=True, cuda_only=False),
    Check("sync", check_sync, per_device=True, cuda_only=True),
    Check("checkpoint", check_checkpoint, per_device=True, cuda_only=False),
    Check("weights", check_weights, per_device=True, cuda_only=False),
    Check("timing", check_timing, per_device=True, cuda_only=False),
    Check("resume", check_resume, per_device=False, cuda_only=True),
    Check("bench-update", check_bench_update, per_device=False, cuda_only=True),
    Check("bench-learner", check_bench_learner, per_device=False, cuda_only=True),
    Check("train", check_train, per_device=False, cuda_only=True),
    Check("train-contexts", check_train_contexts, per_device=False, cuda_only=True),
    Check("evaluate-cpu", check_evaluate_cpu, per_device=False, cuda_only=True),
    Check("export-cpu", check_export_cpu, per_device=False, cuda_only=True),
)


@dataclass(frozen=True)
class Result:
    check: str
    device: str
    status: Literal["PASS", "FAIL", "SKIP"]
    detail: str

    def line(self) -> str:
        return f"{self.status} {self.check:<14} {self.device:<7} {self.detail}"


def run_one(ctx: Context, check: Check, device: str) -> Result:
    """One check on one device; whatever it raises is its failure, with the message."""
    if check.cuda_only and not devices.is_cuda(device):
        return Result(check.name, device, "SKIP", "needs a CUDA device")
    if ctx.left_s() <= 0:
        return Result(
            check.name, device, "FAIL", f"not run: the {ctx.cfg.budget_s:.0f} s budget (--budget-s) was spent"
        )
    start = time.monotonic()
    try:
        ok, detail = check.run(ctx, device)
    except Exception as err:  # a check's failure, whatever it is: reported, and the next check runs
        log.debug("%s on %s raised", check.name, device, exc_info=True)
        ok, detail = False, f"raised {one_line(err, 400)}"
    return Result(check.name, device, "PASS" if ok else "FAIL", f"{detail} [{time.monotonic() - start:.1f} s]")


def default_devices() -> tuple[str, ...]:
    """The first and the last visible CUDA device (one, if there is one); none without CUDA."""
    if not torch.cuda.is_available():
        return ()
    count = torch.cuda.device_count()
    return tuple(dict.fromkeys(("cuda:0", f"cuda:{count - 1}")))


def resolve_devices(names: tuple[str, ...]) -> tuple[str, ...]:
    """Each device checked to exist, `cuda` and `auto` resolved to a `cuda:N` (or cpu), duplicates dropped."""
    resolved = []
    for name in names:
        device = devices.resolve(name)
        resolved.append(str(normal_device(device)) if devices.is_cuda(device) else device)
    return tuple(dict.fromkeys(resolved))


def describe(names: tuple[str, ...]) -> str:
    parts = []
    for name in names:
        if devices.is_cuda(name):
            parts.append(f"{name} {torch.cuda.get_device_name(torch.device(name))}")
        else:
            parts.append(name)
    return ", ".join(parts)


def main(cfg: GpuCheckConfig) -> int:
    """Run the checks; 0 when none failed (or there is no CUDA device and none was asked for), 1 otherwise."""
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not cfg.device and not torch.cuda.is_available():
        print(NO_CUDA)
        return 0
    try:
        chosen = resolve_devices(cfg.device) if cfg.device else default_devices()
    except devices.DeviceError as err:
        print(f"gpu-check: error: {err}", file=sys.stderr)
        return 2
    begin = time.monotonic()
    torch.set_num_threads(cfg.torch_threads or max(1, (os.cpu_count() or 1) - 1))
    work_dir = cfg.work_dir or Path(tempfile.mkdtemp(prefix="gpu-check-"))
    work_dir.mkdir(parents=True, exist_ok=True)
    ctx = Context(cfg, env_spec(cfg.env), chosen, work_dir.resolve(), begin + cfg.budget_s)
    cuda = (
        f"CUDA {torch.version.cuda}, {torch.cuda.device_count()} visible GPU(s)"
        if torch.cuda.is_available()
        else "no CUDA"
    )
    print(f"gpu-check: torch {torch.__version__} ({cuda}); checking {describe(chosen)}; {cfg.env} shapes, "
          f"{'x'.join(map(str, cfg.hidden_sizes))} networks, {torch.get_num_threads()} torch thread(s)")  # fmt: skip
    results = []
    for check in CHECKS:
        if cfg.checks and check.name not in cfg.checks:
            continue
        for device in chosen if check.per_device else chosen[-1:]:
            result = run_one(ctx, check, device)
            print(result.line(), flush=True)
            results.append(result)
    failed = [r for r in results if r.status == "FAIL"]
    counts = collections.Counter(r.status for r in results)
    named = f" ({', '.join(f'{r.check} {r.device}' for r in failed)})" if failed else ""
    print(
        f"gpu-check: {counts['PASS']} passed, {counts['FAIL']} failed{named}, {counts['SKIP']} skipped "
        f"in {time.monotonic() - begin:.0f} s; work dir {ctx.work_dir}"
    )
    return 1 if failed else 0


def parse(argv: list[str] | None = None) -> GpuCheckConfig:
    return parse_command(GpuCheckConfig, argv, prog="gpu-check")


def cli(argv: list[str] | None = None) -> None:
    sys.exit(main(parse(argv)))


if __name__ == "__main__":
    cli()
