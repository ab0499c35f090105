"""Update benchmark (issue 13, item 4): what pays inside one TD3 update on this machine.

FetchPush-v4 shapes, 3 x 256 networks, B = 256 and B = 2048, normalisation included as in the
learner's `train_step` (normaliser update, its `BatchStager`, `TD3.update`). Variants, each with its own
agent built from the same seed, timed in interleaved rounds (the order reversed every other
round), so that load from elsewhere on the machine weighs on all of them alike; each round's
time is divided by today's in the same round, and the table shows the median ratio and its
spread over the rounds:

- today: the learner's `BatchStager` (one kept for the run) + `TD3.update` on one torch thread
  (the learner's setting on 2 cores);
- the same on two torch threads (`torch.set_num_threads(2)`);
- one buffer: the batch written into one preallocated float32 buffer, normalised in place
  (`np.subtract/divide/clip(out=)`), the tensors `torch.from_numpy` views of it, instead of
  `np.array` + `torch.as_tensor` per field (three temporaries per normalised field);
- fused Adam + foreach polyak: `Adam(fused=True)` and one `torch._foreach_mul_/add_` over the
  three target networks instead of a Python loop over their parameters;
- both of the above;
- fused twin critics: both critics as one stack of `baddbmm` layers (weights [2, in, out]);
- `torch.compile` of the critic and actor losses (AOTAutograd compiles their backward too);
  its compile time, from a fresh inductor cache, is printed apart; if compiling fails, why.

The eager variants are checked against today's: the same start, batches and torch RNG give the
same actor after 4 updates (printed; asserted to 1e-4). The CUDA test (skipped without a GPU)
compares today's `BatchStager` on cuda (two persistent pinned slots, one non-blocking copy a
batch) with the benchmark's own `PinnedBatcher` (a pinned buffer and a device buffer per slot),
alone and with `LazyMetricsTD3` (the update written out, its polyak as one foreach).

Prints figures; asserts nothing about timings, only that each variant was measured (every round,
finite times above zero).
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from support.data import random_batch
from timing import assert_measured
from torch import nn

from d2sr.core.envs import env_spec
from d2sr.core.networks import Critic
from d2sr.core.normalizer import Normalizer
from d2sr.learner import td3 as td3_mod
from d2sr.learner.td3 import TD3, Batch, BatchStager, TD3Params

pytestmark = pytest.mark.bench

ENV = "FetchPush-v4"
HIDDEN = (256, 256, 256)
BATCHES = (256, 2048)
ROUNDS = int(os.environ.get("D2SR_BENCH_UPDATE_ROUNDS", "7"))
BLOCK_S = float(os.environ.get("D2SR_BENCH_UPDATE_BLOCK_S", "0.6"))
"""Wall seconds each variant runs per round (a whole, even number of updates)."""
KEEP_BELOW = 0.95
"""A variant is worth keeping when its median ratio is below this and it won most rounds."""
Raw = dict[str, np.ndarray]


def paper_params() -> TD3Params:
    """The paper's TD3 settings (`TD3Params.of(LearnerConfig())` where it exists)."""
    if hasattr(TD3Params, "of"):
        from d2sr.core.config import LearnerConfig

        return TD3Params.of(LearnerConfig())
    return TD3Params()


# --- candidate: fewer Python/allocator round trips in the batch path ---------------------


def normalise_into(x: np.ndarray, norm: Normalizer, out: np.ndarray) -> None:
    """`norm(x)` written into `out` (float32) without temporaries: same maths as Normalizer.__call__."""
    np.subtract(x, norm.mean, out=out)
    np.divide(out, norm.std, out=out)
    np.clip(out, -norm.clip, norm.clip, out=out)


def polyak_all(td3: TD3, polyak: float) -> None:
    """The three target updates of a TD3 step (the variants below share them)."""
    for target, online in (
        (td3.target_actor, td3.actor),
        (td3.target_critic1, td3.critic1),
        (td3.target_critic2, td3.critic2),
    ):
        td3_mod.polyak_update(target, online, polyak)


class OneBuffer:
    """A batch written into one preallocated float32 buffer whose fields are contiguous slices;
    the Batch holds `torch.from_numpy` views of it, made once. The buffer is overwritten by the
    next call: safe on CPU, where nothing holds a Batch after its update returns."""

    FIELDS = ("obs", "goal", "action", "reward", "next_obs", "target_low", "target_high")

    def __init__(self, batch_size: int, obs_dim: int, goal_dim: int, act_dim: int, pin: bool = False) -> None:
        widths = {"obs": obs_dim, "goal": goal_dim, "action": act_dim, "next_obs": obs_dim}
        total = batch_size * sum(widths.get(name, 1) for name in self.FIELDS)
        self.flat = torch.empty(total, dtype=torch.float32, pin_memory=pin)
        host = self.flat.numpy()
        self.arrays: dict[str, np.ndarray] = {}
        self.tensors: dict[str, torch.Tensor] = {}
        offset = 0
        for name in self.FIELDS:
            width = widths.get(name, 1)
            shape = (batch_size, width) if name in widths else (batch_size,)
            self.arrays[name] = host[offset : offset + batch_size * width].reshape(shape)
            self.tensors[name] = self.flat[offset : offset + batch_size * width].view(shape)
            offset += batch_size * width

    def fill(self, raw: Raw, obs_norm: Normalizer, goal_norm: Normalizer) -> None:
        """Normalised obs, goal, next_obs and the raw other fields, written in place."""
        a = self.arrays
        normalise_into(raw["obs"], obs_norm, a["obs"])
        normalise_into(raw["goal"], goal_norm, a["goal"])
        normalise_into(raw["next_obs"], obs_norm, a["next_obs"])
        for name in ("action", "reward", "target_low", "target_high"):
            np.copyto(a[name], raw[name], casting="same_kind")

    def __call__(self, raw: Raw, obs_norm: Normalizer, goal_norm: Normalizer) -> Batch:
        self.fill(raw, obs_norm, goal_norm)
        return Batch(**self.tensors)


class PinnedBatcher:
    """CUDA: `slots` pinned host buffers, each copied whole to its device buffer with
    `non_blocking=True`; a slot's host side is rewritten only after its last copy finished
    (a CUDA event), and its device side is stream-ordered after the update that read it."""

    def __init__(self, batch_size: int, dims: tuple[int, int, int], device: torch.device, slots: int = 2) -> None:
        self.host = [OneBuffer(batch_size, *dims, pin=True) for _ in range(slots)]
        self.device = [{k: torch.empty_like(v, device=device) for k, v in h.tensors.items()} for h in self.host]
        self.flat = [torch.empty_like(h.flat, device=device) for h in self.host]
        for h, flat, dev in zip(self.host, self.flat, self.device, strict=True):
            offset = 0
            for name in OneBuffer.FIELDS:  # device views into one flat buffer, as on the host
                n = h.tensors[name].numel()
                dev[name] = flat[offset : offset + n].view(h.tensors[name].shape)
                offset += n
        self.events: list[torch.cuda.Event | None] = [None] * slots
        self.next = 0

    def __call__(self, raw: Raw, obs_norm: Normalizer, goal_norm: Normalizer) -> Batch:
        i = self.next
        self.next = (i + 1) % len(self.host)
        event = self.events[i]
        if event is not None:
            event.synchronize()
        self.host[i].fill(raw, obs_norm, goal_norm)
        self.flat[i].copy_(self.host[i].flat, non_blocking=True)
        self.events[i] = torch.cuda.Event()
        self.events[i].record()
        return Batch(**self.device[i])


# --- candidate: fused Adam and one foreach polyak ------------------------------------------


def polyak_foreach(targets: list[torch.Tensor], onlines: list[torch.Tensor], polyak: float) -> None:
    """target <- polyak * target + (1 - polyak) * online, for all pairs in two foreach calls."""
    with torch.no_grad():
        torch._foreach_mul_(targets, polyak)
        torch._foreach_add_(targets, onlines, alpha=1.0 - polyak)


class LeanTD3(TD3):
    """TD3.update with `Adam(fused=True)` (foreach where fused is refused) and the target
    networks' polyak averaging as one foreach over all their parameters."""

    def reset(self) -> None:
        super().reset()
        p = self.params
        self.optimizer_kind = "fused"
        try:
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=p.actor_lr, fused=True)
            self.critic_opt = torch.optim.Adam(
                [*self.critic1.parameters(), *self.critic2.parameters()], lr=p.critic_lr, fused=True
            )
        except (RuntimeError, ValueError):
            self.optimizer_kind = "foreach"
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=p.actor_lr, foreach=True)
            self.critic_opt = torch.optim.Adam(
                [*self.critic1.parameters(), *self.critic2.parameters()], lr=p.critic_lr, foreach=True
            )
        pairs = [
            (self.target_actor, self.actor),
            (self.target_critic1, self.critic1),
            (self.target_critic2, self.critic2),
        ]
        self._targets = [t for target, _ in pairs for t in target.parameters()]
        self._onlines = [o for _, online in pairs for o in online.parameters()]

    def polyak_all(self) -> None:
        polyak_foreach(self._targets, self._onlines, self.params.polyak)

    def update(self, batch: Batch) -> dict[str, float]:
        """TD3.update, step for step, with the polyak loop replaced by `polyak_all`."""
        p = self.params
        loss_q, info = td3_mod.critic_loss(
            batch, self.critic1, self.critic2, self.target_actor, self.target_critic1, self.target_critic2, p
        )
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        self.updates += 1
        metrics = {"critic_loss": float(loss_q.detach()), **info, "actor_loss": float("nan")}
        if self.updates % p.policy_delay == 0:
            loss_pi = td3_mod.actor_loss(batch, self.actor, self.critic1, p.action_l2)
            self.actor_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_opt.step()
            self.polyak_all()
            metrics["actor_loss"] = float(loss_pi.detach())
        return metrics


# --- candidate: the twin critics as one batched MLP ------------------------------------------


class TwinCritic(nn.Module):
    """Two critics of the same shape as one stack: layer i is weight [2, in, out], bias [2, 1, out]."""

    def __init__(self, c1: Critic, c2: Critic) -> None:
        super().__init__()
        pairs = [(a, b) for a, b in zip(c1.net, c2.net, strict=True) if isinstance(a, nn.Linear)]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([a.weight.detach(), b.weight.detach()]).transpose(1, 2).contiguous())
            for a, b in pairs
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.stack([a.bias.detach(), b.bias.detach()]).unsqueeze(1)) for a, b in pairs
        )

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """[2, B]: Q1 and Q2."""
        x = torch.cat([obs, goal, action], dim=-1).expand(2, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.relu(x)
        return x.squeeze(-1)

    def q1(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """[B]: Q1 alone (the actor's loss), through the first slice of each layer."""
        x = torch.cat([obs, goal, action], dim=-1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.addmm(b[0], x, w[0])
            if i < last:
                x = torch.relu(x)
        return x.squeeze(-1)


class FusedCriticTD3(TD3):
    """TD3 whose critics (and their targets) are one TwinCritic each; same maths as TD3.update."""

    def reset(self) -> None:
        super().reset()
        self.twin = TwinCritic(self.critic1, self.critic2).to(self.device)
        self.target_twin = TwinCritic(self.target_critic1, self.target_critic2).to(self.device).requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.twin.parameters(), lr=self.params.critic_lr)

    def update(self, batch: Batch) -> dict[str, float]:
        p = self.params
        with torch.no_grad():
            next_action = td3_mod.smoothed_target_action(
                self.target_actor, batch.next_obs, batch.goal, p.target_noise, p.target_noise_clip
            )
            q_next = self.target_twin(batch.next_obs, batch.goal, next_action)
            y = td3_mod.td_target(batch.reward, q_next[0], q_next[1], p.gamma, batch.target_low, batch.target_high)
        q = self.twin(batch.obs, batch.goal, batch.action)
        loss_q = (q - y).pow(2).mean(dim=1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        self.updates += 1
        metrics = {
            "critic_loss": float(loss_q.detach()),
            "mean_q": float(q[0].detach().mean()),
            "mean_target": float(y.mean()),
            "actor_loss": float("nan"),
        }
        if self.updates % p.policy_delay == 0:
            action = self.actor(batch.obs, batch.goal)
            loss_pi = -self.twin.q1(batch.obs, batch.goal, action).mean() + p.action_l2 * action.pow(2).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_opt.step()
            td3_mod.polyak_update(self.target_actor, self.actor, p.polyak)
            td3_mod.polyak_update(self.target_twin, self.twin, p.polyak)
            metrics["actor_loss"] = float(loss_pi.detach())
        return metrics


# --- candidate: torch.compile of the losses ----------------------------------------------------


class CompiledTD3(TD3):
    """TD3.update with the critic and actor losses (forward; AOTAutograd compiles the backward)
    under `torch.compile`; the metrics are returned as tensors from the graph and read outside
    it, so that each loss is one graph. Optimizer steps and polyak stay eager."""

    def reset(self) -> None:
        super().reset()
        self._critic = torch.compile(self._critic_terms, dynamic=False)
        self._actor = torch.compile(self._actor_term, dynamic=False)

    def _critic_terms(
        self,
        obs: torch.Tensor,
        goal: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        low: torch.Tensor,
        high: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        p = self.params
        with torch.no_grad():
            next_action = td3_mod.smoothed_target_action(
                self.target_actor, next_obs, goal, p.target_noise, p.target_noise_clip
            )
            y = td3_mod.td_target(
                reward,
                self.target_critic1(next_obs, goal, next_action),
                self.target_critic2(next_obs, goal, next_action),
                p.gamma,
                low,
                high,
            )
        q1 = self.critic1(obs, goal, action)
        q2 = self.critic2(obs, goal, action)
        loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        return loss, q1.detach().mean(), y.mean()

    def _actor_term(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        action = self.actor(obs, goal)
        return -self.critic1(obs, goal, action).mean() + self.params.action_l2 * action.pow(2).mean()

    def update(self, batch: Batch) -> dict[str, float]:
        p = self.params
        b = batch
        loss_q, mean_q, mean_target = self._critic(
            b.obs, b.goal, b.action, b.reward, b.next_obs, b.target_low, b.target_high
        )
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        self.updates += 1
        metrics = {
            "critic_loss": float(loss_q.detach()),
            "mean_q": float(mean_q),
            "mean_target": float(mean_target),
            "actor_loss": float("nan"),
        }
        if self.updates % p.policy_delay == 0:
            loss_pi = self._actor(b.obs, b.goal)
            self.actor_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_opt.step()
            polyak_all(self, p.polyak)
            metrics["actor_loss"] = float(loss_pi.detach())
        return metrics


class LazyMetricsTD3(TD3):
    """CUDA: TD3.update written out, its metrics as tensors (no float() read, a device sync each:
    today's TD3.update reads none either) and the polyak averaging as one foreach (`polyak_all`)."""

    def update(self, batch: Batch) -> dict[str, Any]:  # type: ignore[override]
        p = self.params
        with torch.no_grad():
            next_action = td3_mod.smoothed_target_action(
                self.target_actor, batch.next_obs, batch.goal, p.target_noise, p.target_noise_clip
            )
            y = td3_mod.td_target(
                batch.reward,
                self.target_critic1(batch.next_obs, batch.goal, next_action),
                self.target_critic2(batch.next_obs, batch.goal, next_action),
                p.gamma,
                batch.target_low,
                batch.target_high,
            )
        q1 = self.critic1(batch.obs, batch.goal, batch.action)
        q2 = self.critic2(batch.obs, batch.goal, batch.action)
        loss_q = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        self.updates += 1
        metrics: dict[str, Any] = {"critic_loss": loss_q.detach(), "mean_q": q1.detach().mean()}
        if self.updates % p.policy_delay == 0:
            loss_pi = td3_mod.actor_loss(batch, self.actor, self.critic1, p.action_l2)
            self.actor_opt.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_opt.step()
            polyak_all(self, p.polyak)
            metrics["actor_loss"] = loss_pi.detach()
        return metrics


class NoUpdate(TD3):
    """A TD3 whose update does nothing: times the batch path alone."""

    def update(self, batch: Batch) -> dict[str, float]:
        return {}


# --- the harness ---------------------------------------------------------------------------------


@dataclasses.dataclass
class Variant:
    """One way of doing the learner's `train_step`: `step(raw)` is one update from a raw batch."""

    name: str
    threads: int
    step: Callable[[Raw], object]
    agent: TD3 | None = None
    cls: type[TD3] = TD3
    batcher: str = "stager"
    wall_ms: list[float] = dataclasses.field(default_factory=list)
    cpu_ms: list[float] = dataclasses.field(default_factory=list)
    note: str = ""


def build_step(
    cls: type[TD3], batch_size: int, batcher: str, device: str = "cpu"
) -> tuple[TD3, Callable[[Raw], object]]:
    """A fresh agent of `cls` (seed 0) and its one-update step: normaliser update, batch, update."""
    spec = env_spec(ENV)
    torch.manual_seed(0)
    agent = cls(spec.obs_dim, spec.goal_dim, spec.act_dim, HIDDEN, paper_params(), device)
    obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
    dims = (spec.obs_dim, spec.goal_dim, spec.act_dim)
    if batcher == "stager":
        stager = BatchStager(device)  # one for the run, as the learner keeps

        def to_batch(raw: Raw) -> Batch:
            return stager(**raw, obs_norm=obs_norm, goal_norm=goal_norm)

    elif batcher == "one_buffer":
        one = OneBuffer(batch_size, *dims)

        def to_batch(raw: Raw) -> Batch:
            return one(raw, obs_norm, goal_norm)

    elif batcher == "pinned":
        pinned = PinnedBatcher(batch_size, dims, torch.device(device))

        def to_batch(raw: Raw) -> Batch:
            return pinned(raw, obs_norm, goal_norm)

    else:
        raise ValueError(batcher)

    def step(raw: Raw) -> object:
        obs_norm.update(raw["obs"])
        goal_norm.update(raw["goal"])
        return agent.update(to_batch(raw))

    return agent, step


def run_rounds(variants: list[Variant], raw: Raw, n: int, rounds: int, sync: Callable[[], None]) -> None:
    """`rounds` interleaved rounds of `n` updates per variant, the order reversed every other
    round; a variant far slower than planned stops early, at an even count (policy delay 2)."""
    cap_s = 4.0 * BLOCK_S
    for r in range(rounds):
        order = variants if r % 2 == 0 else variants[::-1]
        for v in order:
            torch.set_num_threads(v.threads)
            sync()
            wall0, cpu0 = time.perf_counter(), time.process_time()
            done = 0
            while done < n:
                v.step(raw)
                v.step(raw)
                done += 2
                if time.perf_counter() - wall0 > cap_s:
                    sync()
                    break
            sync()
            v.wall_ms.append((time.perf_counter() - wall0) * 1e3 / done)
            v.cpu_ms.append((time.process_time() - cpu0) * 1e3 / done)
    torch.set_num_threads(1)


def ratios(v: Variant, ref: Variant, clock: str = "wall") -> list[float]:
    """Per-round ratio of `v` to `ref` in wall time or in this process's CPU time."""
    mine, theirs = (v.wall_ms, ref.wall_ms) if clock == "wall" else (v.cpu_ms, ref.cpu_ms)
    return [a / b for a, b in zip(mine, theirs, strict=True)]


def deciding_clock(v: Variant, ref: Variant) -> str:
    """CPU time decides between variants on the same threads (on a loaded machine it is what one
    update costs; wall time there is mostly waiting for a core); wall time decides a thread change."""
    return "cpu" if v.threads == ref.threads else "wall"


def verdict(v: Variant, ref: Variant) -> str:
    if v is ref:
        return "reference"
    clock = deciding_clock(v, ref)
    rs = ratios(v, ref, clock)
    med, wins = statistics.median(rs), sum(r < 1.0 for r in rs)
    wall_med = statistics.median(ratios(v, ref, "wall"))
    tally = f"by {clock}: {wins}/{len(rs)} rounds faster"
    if med < KEEP_BELOW and wins > len(rs) / 2 and wall_med < 1.0:
        return f"keep ({tally})"
    if med <= 1.0 / KEEP_BELOW:
        return f"no: within noise ({tally})"
    return f"no: slower ({tally})"


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.3f} [{min(values):.3f}-{max(values):.3f}]"


def print_table(title: str, variants: list[Variant], ref: Variant, unit: str = "update") -> None:
    print(title)
    print(
        f"  {'variant':<44} {'wall ms/' + unit:>15} {'CPU ms/' + unit:>14}  "
        f"{'wall ratio: median [min-max]':<29} {'CPU ratio: median [min-max]':<29} keep?"
    )
    for v in variants:
        print(
            f"  {v.name:<44} {statistics.median(v.wall_ms):>15.2f} {statistics.median(v.cpu_ms):>14.2f}  "
            f"{spread(ratios(v, ref)):<29} {spread(ratios(v, ref, 'cpu')):<29} {verdict(v, ref)}"
        )
        if v.note:
            print(f"      {v.note}")


def calibrate(v: Variant, raw: Raw, sync: Callable[[], None]) -> float:
    """Seconds per update of `v` on its threads after 4 warm-up updates (median of 6; 10 in all,
    so that every variant's policy-delay phase stays the same)."""
    torch.set_num_threads(v.threads)
    for _ in range(4):
        v.step(raw)
    times = []
    for _ in range(6):
        sync()
        start = time.perf_counter()
        v.step(raw)
        sync()
        times.append(time.perf_counter() - start)
    torch.set_num_threads(1)
    return statistics.median(times)


def actor_drift(cls: type[TD3], batcher: str, batch_size: int, raws: list[Raw]) -> float:
    """Max |actor param - today's| after the same 4 updates from the same start and torch RNG."""
    results = []
    for c, b in ((TD3, "stager"), (cls, batcher)):
        agent, step = build_step(c, batch_size, b)
        torch.manual_seed(1)
        for raw in raws:
            step(raw)
        results.append(torch.cat([p.detach().flatten() for p in agent.actor.parameters()]))
    return float((results[0] - results[1]).abs().max())


def assert_rounds_measured(variants: list[Variant]) -> None:
    """Every variant ran every round, in a finite time above zero on both clocks."""
    for v in variants:
        assert len(v.wall_ms) == len(v.cpu_ms) == ROUNDS, f"{v.name}: {len(v.wall_ms)} of {ROUNDS} rounds"
        assert_measured(
            **{
                f"{v.name}: {clock} ms, round {i + 1}": ms
                for clock, times in (("wall", v.wall_ms), ("CPU", v.cpu_ms))
                for i, ms in enumerate(times)
            }
        )


def machine_note() -> str:
    load = os.getloadavg()
    return (
        f"  machine: {os.cpu_count()} cores, torch {torch.__version__}, load average {load[0]:.2f} / {load[1]:.2f} "
        f"(1/5 min); the machine was LOADED (other training runs beside this one), so wall times are "
        f"inflated and noisy: read the interleaved ratios, not the absolute ms"
    )


@pytest.mark.parametrize("batch_size", BATCHES)
def test_update_variants_cpu(batch_size: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = env_spec(ENV)
    rng = np.random.default_rng(0)
    raw = random_batch(batch_size, spec.obs_dim, spec.goal_dim, spec.act_dim, rng)
    torch.set_num_threads(1)
    nosync: Callable[[], None] = lambda: None  # noqa: E731

    variants: list[Variant] = []
    for name, threads, cls, batcher in (
        ("today: BatchStager + TD3.update, 1 thread", 1, TD3, "stager"),
        ("same code, 2 torch threads", 2, TD3, "stager"),
        ("one buffer + from_numpy, 1 thread", 1, TD3, "one_buffer"),
        ("fused Adam + foreach polyak, 1 thread", 1, LeanTD3, "stager"),
        ("one buffer + fused Adam/foreach, 1 thread", 1, LeanTD3, "one_buffer"),
        ("one buffer + fused Adam/foreach, 2 threads", 2, LeanTD3, "one_buffer"),
        ("fused twin critics (baddbmm), 1 thread", 1, FusedCriticTD3, "stager"),
    ):
        agent, step = build_step(cls, batch_size, batcher)
        variants.append(Variant(name, threads, step, agent, cls, batcher))
    for v in variants:
        if isinstance(v.agent, LeanTD3) and v.agent.optimizer_kind != "fused":
            v.note = "Adam(fused=True) refused on this build: foreach Adam used"
    today_s = calibrate(variants[0], raw, nosync)

    # torch.compile: cold compile time from a fresh inductor cache, counted apart.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    compiled: Variant | None = None
    compile_s = math.nan
    try:
        torch._dynamo.reset()
        agent, step = build_step(CompiledTD3, batch_size, "stager")
        start = time.perf_counter()
        step(raw)  # compiles the critic loss (forward and backward)
        step(raw)  # compiles the actor loss (policy delay 2)
        compile_s = time.perf_counter() - start - 2 * today_s
        compiled = Variant("torch.compile of both losses, 1 thread", 1, step, agent, CompiledTD3)
        compile_note = f"compile time {compile_s:.1f} s (first 2 updates less 2 eager ones, fresh inductor cache)"
    except Exception as err:  # the benchmark reports why compile is no option here
        compile_note = f"torch.compile FAILED on this build: {type(err).__name__}: {str(err).splitlines()[0][:300]}"
    if compiled is not None:
        variants.append(compiled)
    for v in variants[1:]:
        calibrate(v, raw, nosync)

    # Batch preparation alone (normaliser update + batch): today's and the one buffer.
    prep: list[Variant] = []
    for name, batcher in (("batch prep only: BatchStager", "stager"), ("batch prep only: one buffer", "one_buffer")):
        agent, step = build_step(NoUpdate, batch_size, batcher)
        prep.append(Variant(name, 1, step, agent, NoUpdate, batcher))

    n = max(2, 2 * round(BLOCK_S / today_s / 2))
    n_prep = 20 * n
    run_rounds(variants, raw, n, ROUNDS, nosync)
    run_rounds(prep, raw, n_prep, ROUNDS, nosync)
    assert_measured(today_update_s=today_s)
    assert_rounds_measured(variants + prep)

    # Same maths as today (compile aside: inductor draws its own random numbers).
    checked: dict[tuple[type[TD3], str], str] = {}
    for v in variants:
        if v.cls is not CompiledTD3:
            checked.setdefault((v.cls, v.batcher), v.name)
    checked.pop((TD3, "stager"))
    drifts = {name: actor_drift(cls, batcher, batch_size, [raw] * 4) for (cls, batcher), name in checked.items()}

    print()
    print_table(
        f"TD3 update, {ENV} (obs {spec.obs_dim}, goal {spec.goal_dim}, act {spec.act_dim}), 3x{HIDDEN[0]}, "
        f"B = {batch_size}: {ROUNDS} interleaved rounds of {n} updates per variant (normalisation included)",
        variants,
        variants[0],
    )
    print(f"  {'torch.compile':<44} {compile_note}")
    if compiled is not None:
        saved_ms = statistics.median(variants[0].cpu_ms) - statistics.median(compiled.cpu_ms)
        if saved_ms > 0:
            print(f"  {'':<44} pays back after {compile_s * 1e3 / saved_ms:,.0f} updates at the median CPU-time saving")
        else:
            print(f"  {'':<44} never pays back: not faster than today's update")
    print(
        f"  {'':<44} (a 300-epoch run does {300 * 50 * 40:,} updates; a D2SR reset builds new networks: one more compile)"
    )
    print_table(f"  batch path alone (normaliser update + batch), {n_prep} per round:", prep, prep[0], "batch")
    share = statistics.median(prep[0].wall_ms) / statistics.median(variants[0].wall_ms)
    print(f"  batch path share of today's update: {share:.1%} (the most fewer allocations can save)")
    print("  same maths: max |actor param - today's| after 4 identical updates (1e-4 asserted):")
    for name, drift in drifts.items():
        print(f"    {name:<44} {drift:.2e}")
    print(machine_note())
    for name, drift in drifts.items():
        assert drift < 1e-4, f"{name} does not compute today's update (drift {drift})"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU on this machine (pinned/non_blocking path)")
@pytest.mark.parametrize("batch_size", BATCHES)
def test_update_variants_cuda(batch_size: int) -> None:
    spec = env_spec(ENV)
    raw = random_batch(batch_size, spec.obs_dim, spec.goal_dim, spec.act_dim, np.random.default_rng(0))
    sync = torch.cuda.synchronize
    variants: list[Variant] = []
    for name, cls, batcher in (
        ("today: BatchStager(cuda) + TD3.update", TD3, "stager"),
        ("PinnedBatcher (pinned + device buffer per slot)", TD3, "pinned"),
        ("PinnedBatcher + LazyMetricsTD3 (foreach polyak)", LazyMetricsTD3, "pinned"),
    ):
        agent, step = build_step(cls, batch_size, batcher, device="cuda")
        variants.append(Variant(name, torch.get_num_threads(), step, agent, cls, batcher))
    today_s = calibrate(variants[0], raw, sync)
    for v in variants[1:]:
        calibrate(v, raw, sync)
    n = max(2, 2 * round(BLOCK_S / today_s / 2))
    run_rounds(variants, raw, n, ROUNDS, sync)
    assert_measured(today_update_s=today_s)
    assert_rounds_measured(variants)
    print()
    print_table(
        f"TD3 update on {torch.cuda.get_device_name()}, {ENV}, B = {batch_size}: {ROUNDS} rounds of {n} updates",
        variants,
        variants[0],
    )
    print(machine_note())
