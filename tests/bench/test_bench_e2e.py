"""End-to-end benchmark: wall time and env steps until FetchReach-v4 test success >= 0.9,
d2sr (real replay, learner and `--n 2` actor processes over Zenoh on loopback, `cpu` profile)
against Stable-Baselines3 TD3 + HER run in the same test on the same machine, one after the
other so that they never compete for the cores. Prints the figures and their ratio; asserts
nothing about speed, only that both runs completed with sane figures.

Like for like: both learn the sparse reward (d2sr method `sparse`; SB3's HER relabels with the
env's own sparse `compute_reward`), HER `future` with k = 4, 3 x 256 actor and critics, batch
256, TD3 with gamma 0.98, tau 0.05, lr 1e-3, policy delay 2, target noise 0.2 (clip 0.5),
Gaussian action noise 0.2, 1000 transitions before the first update. An epoch is 10 episodes
(500 env steps); after each, 10 deterministic test episodes count success at the last step.
SB3 does one update per env step (train_freq 1, gradient_steps 1); d2sr's `cpu` profile has
the paper's 40 updates per 50-step episode (0.8 per step), enforced by the replay's rate
limiter. Both stop at the first epoch with test success >= 0.9, or at MAX_STEPS.
"""

from __future__ import annotations

import importlib.util
import os
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh
from support.processes import ServiceProcess
from timing import assert_measured

from d2sr.core import codec
from d2sr.core.envs import make_env
from d2sr.core.keys import Keys
from d2sr.core.transport import subscribe
from d2sr.v1.learner_pb2 import LearnerMetrics

pytestmark = pytest.mark.bench

ENV = "FetchReach-v4"
EPISODE_STEPS = 50
EPISODES_PER_EPOCH = 10
EVAL_EPISODES = 10
STEPS_PER_EPOCH = EPISODES_PER_EPOCH * EPISODE_STEPS
MAX_STEPS = 15_000  # 30 epochs; both usually succeed well before
TIME_LIMIT_S = 420.0
TARGET = 0.9
SB3_THREADS = 1
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU"))]


@dataclass(frozen=True)
class Outcome:
    """When a run first reached the target (or where it stopped): wall seconds from the start
    of learning, env steps, the epoch's test success, and the epochs it evaluated."""

    wall_s: float
    env_steps: int
    success: float
    epochs: int
    reached: bool


def run_ours(
    service: Callable[..., ServiceProcess],
    hub: zenoh.Session,
    connect_args: list[str],
    run: str,
    device: str,
    out_dir: Path,
) -> tuple[Outcome, float]:
    """Our three services; the clock starts when the replay process is launched (start-up
    counted, as a user waits for it too). Returns the outcome and the start-up share of it."""
    metrics: queue.Queue[LearnerMetrics] = queue.Queue()
    sub = subscribe(hub, Keys(run).metrics, lambda s: metrics.put(codec.parse(LearnerMetrics, s.payload.to_bytes())))
    common = ["--run", run, "--profile", "cpu", *connect_args]
    method = ["--method", "sparse"]
    start = time.perf_counter()
    replay = service("d2sr.replay.main", *common, *method, "--env", ENV)
    replay.wait_for_log("replay ready", 60)
    learner = service(
        "d2sr.learner.main",
        *common,
        *method,
        "--env", ENV, "--device", device, "--episodes-per-epoch", str(EPISODES_PER_EPOCH),
        "--eval-episodes", str(EVAL_EPISODES), "--epochs", str(MAX_STEPS // STEPS_PER_EPOCH), "--eval-timeout-s", "30",
        "--out-dir", str(out_dir),
    )  # fmt: skip
    learner.wait_for_log("learner ready", 90)
    actor = service("d2sr.actor.main", *common, "--env", ENV, "--n", "2", "--id-prefix", "e2e")
    actor.wait_for_log("actor ready", 60)
    startup_s = time.perf_counter() - start
    last: LearnerMetrics | None = None
    epochs = 0
    try:
        while time.perf_counter() - start < TIME_LIMIT_S:
            try:
                m = metrics.get(timeout=1.0)
            except queue.Empty:
                assert learner.alive() and replay.alive() and actor.alive(), learner.log()[-3000:]
                if last is not None and last.epoch >= MAX_STEPS // STEPS_PER_EPOCH:
                    break
                continue
            last, epochs = m, epochs + 1
            if m.test_success >= TARGET:
                break
            if m.env_steps >= MAX_STEPS:
                break
    finally:
        sub.undeclare()
    wall = time.perf_counter() - start
    for proc in (actor, learner, replay):  # nothing of ours may compete with the SB3 run
        proc.terminate()
    assert last is not None, f"no epoch finished in {TIME_LIMIT_S} s: {learner.log()[-3000:]}"
    return Outcome(wall, int(last.env_steps), last.test_success, epochs, last.test_success >= TARGET), startup_s


def run_sb3(device: str, seed: int = 0) -> Outcome:
    """SB3 TD3 + HerReplayBuffer on the same env, one process; the clock starts before the
    model is built."""
    from stable_baselines3 import TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.her import HerReplayBuffer

    env, eval_env = make_env(ENV), make_env(ENV)
    result: dict[str, float] = {}
    start = time.perf_counter()

    def evaluate(model: TD3, epoch: int) -> float:
        successes = 0.0
        for i in range(EVAL_EPISODES):
            obs, _ = eval_env.reset(seed=10_000 + epoch * EVAL_EPISODES + i)
            info: dict = {}
            for _ in range(EPISODE_STEPS):
                action, _ = model.predict(obs, deterministic=True)
                obs, _, _, _, info = eval_env.step(action)
            successes += float(info["is_success"])
        return successes / EVAL_EPISODES

    class EpochEval(BaseCallback):
        """10 deterministic test episodes after every epoch's worth of env steps; stops
        training at the first epoch at the target."""

        def _on_step(self) -> bool:
            if self.num_timesteps % STEPS_PER_EPOCH:
                return True
            epoch = self.num_timesteps // STEPS_PER_EPOCH
            success = evaluate(self.model, epoch)  # type: ignore[arg-type]
            result.update(success=success, steps=self.num_timesteps, epochs=epoch)
            return success < TARGET and time.perf_counter() - start < TIME_LIMIT_S

    model = TD3(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        policy_kwargs={"net_arch": [256, 256, 256]},
        learning_rate=1e-3,
        buffer_size=1_000_000,
        learning_starts=1000,
        batch_size=256,
        tau=0.05,
        gamma=0.98,
        train_freq=1,
        gradient_steps=1,
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        action_noise=NormalActionNoise(np.zeros(4), 0.2 * np.ones(4)),
        device=device,
        seed=seed,
    )
    model.learn(total_timesteps=MAX_STEPS, callback=EpochEval())
    wall = time.perf_counter() - start
    env.close()
    eval_env.close()
    success = result.get("success", 0.0)
    return Outcome(wall, int(result.get("steps", 0)), success, int(result.get("epochs", 0)), success >= TARGET)


def describe(name: str, o: Outcome) -> str:
    state = "reached" if o.reached else f"NOT reached (best-effort stop at {o.success:.2f})"
    return f"  {name}: {o.wall_s:7.1f} s, {o.env_steps:6d} env steps, {o.epochs} epochs, test success {state}"


@pytest.mark.timeout(2 * TIME_LIMIT_S + 180)
@pytest.mark.parametrize("device", DEVICES)
def test_bench_e2e_fetch_reach_vs_sb3(
    device: str,
    service: Callable[..., ServiceProcess],
    hub: zenoh.Session,
    connect_args: list[str],
    run_name: str,
    tmp_path: Path,
) -> None:
    if importlib.util.find_spec("stable_baselines3") is None:
        pytest.skip("stable-baselines3 is not installed (make bench installs the `sb3` extra; or pip install it)")
    ours, startup_s = run_ours(service, hub, connect_args, run_name, device, tmp_path / "run")
    threads = torch.get_num_threads()
    # One torch thread, as our learner uses here: on 2 busy cores a 2-thread pool is several
    # times slower per update (services/learner/main.py), so this is SB3's faster setting.
    torch.set_num_threads(SB3_THREADS)
    try:
        sb3 = run_sb3(device)
    finally:
        torch.set_num_threads(threads)
    print(f"\nend to end on {ENV} to test success >= {TARGET}, device {device}, {os.cpu_count()} cores")
    for name, o in (("d2sr", ours), ("SB3", sb3)):
        assert_measured(**{f"{name} wall_s": o.wall_s, f"{name} env_steps": o.env_steps, f"{name} epochs": o.epochs})
        assert 0.0 <= o.success <= 1.0, f"{name} test success {o.success}"
    assert_measured(startup_s=startup_s)
    print(describe("d2sr (cpu profile, sparse, 3 services, --n 2)", ours) + f" (start-up {startup_s:.1f} s)")
    print(describe(f"SB3 TD3+HER (1 process, {SB3_THREADS} torch thread)", sb3))
    if ours.reached and sb3.reached:
        print(
            f"  ratio d2sr / SB3: wall time {ours.wall_s / sb3.wall_s:.3f} (goal <= 0.25), "
            f"env steps {ours.env_steps / sb3.env_steps:.3f}"
        )
    else:
        print("  ratio not comparable: a run stopped at its budget before the target (see above)")
