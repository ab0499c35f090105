"""The learner's start-up: the state it starts from (nothing, its own checkpoint with
--resume, a prefix's with --branch-from), the handshake with the replay (wait for it, refuse a
second learner, check it rewards as this learner expects, agree on the reward phase), and the
parts built from them (`start`, whose `Start` the learner is wired from).
"""

from __future__ import annotations

import hashlib
import logging
import random
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from d2sr.core import checkpoint
from d2sr.core import run_dir as run_files
from d2sr.core.config import LearnerConfig
from d2sr.core.envs import EnvSpec, env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import SPARSE, Method, method, phase_name
from d2sr.core.normalizer import Normalizer
from d2sr.core.transport import DuplicateServiceWatch
from d2sr.learner import resume_state
from d2sr.learner.progress import Progress
from d2sr.learner.replay_client import ReplayClient
from d2sr.learner.switch import SetPhaseFn
from d2sr.learner.td3 import TD3, TD3Params
from d2sr.learner.warmup import WarmupLedger
from d2sr.v1.replay_pb2 import ReplayStats

log = logging.getLogger("d2sr.learner")


class RefusalError(Exception):
    """A start-up check failed; the message says why (exit 2)."""


# --- the start-up as a whole ---------------------------------------------------------------


@dataclass(frozen=True)
class Start:
    """What training starts from: the checkpoint's state (None: fresh) and whether it is a
    prefix's, the replay's stats, the parts built from them, and the phase epoch from which the
    replay's batches are valid."""

    started: float
    """The monotonic time the start-up began: the session's wall time counts the wait for a replay too."""
    state: dict[str, Any] | None
    branch: bool
    stats: ReplayStats
    progress: Progress
    warmup: WarmupLedger
    td3: TD3
    obs_norm: Normalizer
    goal_norm: Normalizer
    min_phase_epoch: int
    learner_start: int
    """This start's random number, sent with every sample request (SampleRequest.learner_start)."""
    caught_up: int
    """Episodes the replay stored after the checkpoint, counted at the start (`Progress.catch_up`)."""


def start(cfg: LearnerConfig, session: zenoh.Session, replay: ReplayClient, stop: threading.Event) -> Start | None:
    """The start-up, in order (None if stopped while waiting for a replay); then the run directory
    is made ready. RefusalError, CheckpointError, or TransportError when the replay does not
    acknowledge the run's phase."""
    started = time.monotonic()
    run_method = method(cfg.rewards.method)
    if cfg.switch.reset_warmup_updates and not run_method.reset:
        # Not refused: a --sweep over it reaches every variant of an experiment, Sparse's too.
        log.warning(
            "reset_warmup_updates %d has no effect: method %s never resets its networks",
            cfg.switch.reset_warmup_updates,
            cfg.rewards.method,
        )
    duplicate_watch = DuplicateServiceWatch(session, Keys(cfg.run), "learner")
    try:
        state, branch = initial_state(cfg)
        stats = replay.wait_for_stats(stop)
        if stats is None:
            return None
        # Before anything that touches the replay or the run directory: one learner a run.
        if others := duplicate_watch.wait(stop=stop):
            raise RefusalError(duplicate_watch.refusal(cfg.run, others))
        check_replay(cfg, stats)
        progress, warmup, td3, obs_norm, goal_norm = build(cfg, env_spec(cfg.env), run_method, stats, state)
        if caught_up := progress.catch_up(
            stats.inserted_episodes, stats.inserted_transitions, stats.updates_per_episode, warmup.owed
        ):
            log.info(
                "the replay stored %d episodes after the checkpoint: counted, and the next epoch ends once the "
                "updates owed for them (lost with the last learner) are trained again",
                caught_up,
            )
        min_epoch = agree_on_phase(cfg, stats, progress, run_method, replay.set_phase)
    finally:
        duplicate_watch.close()
    begun = Start(
        started, state, branch, stats, progress, warmup, td3, obs_norm, goal_norm, min_epoch,
        learner_start=secrets.randbits(64) or 1, caught_up=caught_up,
    )  # fmt: skip
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if leftovers := checkpoint.remove_leftovers(run_dir):
        log.info("removed %s, left by a checkpoint write cut short", ", ".join(p.name for p in leftovers))
    if branch:
        record_branch(cfg, begun)
    return begun


def build(
    cfg: LearnerConfig, spec: EnvSpec, run_method: Method, stats: ReplayStats, state: dict[str, Any] | None
) -> tuple[Progress, WarmupLedger, TD3, Normalizer, Normalizer]:
    """Counters, warm-up ledger, networks and normalisers: fresh from the seed, or as `state` holds
    them (the counters catch up with the replay's totals after: `Progress.catch_up`)."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    progress = Progress.from_state(state["progress"]) if state else Progress(phase=run_method.initial_phase)
    warmup = WarmupLedger.from_checkpoint(state) if state else WarmupLedger()
    td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg), torch.device(cfg.device))
    obs_norm = Normalizer(spec.obs_dim, cfg.norm_eps, cfg.norm_clip)
    goal_norm = Normalizer(spec.goal_dim, cfg.norm_eps, cfg.norm_clip)
    if state:
        td3.load_state_dict(state["td3"])
        obs_norm.load_state_dict(state["obs_norm"])
        goal_norm.load_state_dict(state["goal_norm"])
        resume_state.set_rng_state(state["rng"], td3.device, trained_on=state.get("config", {}).get("device"))
    # Versions published after the last checkpoint (a kill -9), or by an earlier learner of
    # this run directory that actors still remember, stay below the ones published now.
    progress.weights_version = max(progress.weights_version, resume_state.read_version(Path(cfg.run_dir)))
    progress.observe_quality(stats.quality)
    if not state and (
        prefill := progress.start_prefill(int(stats.min_size_to_sample), int(stats.transitions), spec.episode_steps)
    ):
        log.info(
            "prefill: the replay's first %d episodes fill it to its minimum size (%d transitions) and are "
            "owed no updates; epoch 1 counts %d episodes after them",
            prefill,
            stats.min_size_to_sample,
            cfg.episodes_per_epoch,
        )
    return progress, warmup, td3, obs_norm, goal_norm


# --- the state to start from ---------------------------------------------------------------


def initial_state(cfg: LearnerConfig) -> tuple[dict[str, Any] | None, bool]:
    """(checkpoint to start from, whether it is a prefix's): this run's own with --resume, else
    the prefix's with --branch-from, else none. A branch shares everything with its prefix
    but the method, so only the method may differ."""
    own = checkpoint.path_in(cfg.run_dir)
    if cfg.resume and (cfg.branch_from is None or own.is_file()):
        state = checkpoint.load(own)
        check_checkpoint(cfg, state, own)
        return state, False
    if cfg.branch_from is None:
        return None, False
    path = checkpoint.path_in(cfg.branch_from)
    state = checkpoint.load(path)
    check_checkpoint(cfg, state, path, branch=True)
    return state, True


def check_checkpoint(cfg: LearnerConfig, state: dict[str, Any], path: Path, *, branch: bool = False) -> None:
    """Refuse a checkpoint of another method, env or network shape (it could not load, or would
    mislead). A branch takes another method, but only from a prefix that has not switched yet."""
    saved = state.get("config", {})
    same = [("env", cfg.env), ("hidden_sizes", list(cfg.hidden_sizes)), ("dense_reward", cfg.rewards.dense_reward)]
    if not branch:
        same.append(("method", cfg.rewards.method))
    for name, now in same:
        was = saved.get(name)
        if was is not None and was != now:
            raise RefusalError(f"checkpoint {path} was trained with {name}={was!r}, this learner has {name}={now!r}")
    if branch:
        progress = state.get("progress", {})
        if progress.get("switched"):
            raise RefusalError(
                f"--branch-from: {path} has switched already; branch from a run still in its dense phase"
            )
        if method(cfg.rewards.method).initial_phase != progress.get("phase"):
            raise RefusalError(
                f"--branch-from: method {cfg.rewards.method!r} does not start in the prefix's phase "
                f"{phase_name(progress.get('phase', 0))}: it cannot continue that run"
            )


def record_branch(cfg: LearnerConfig, begun: Start) -> None:
    """branch.json: what this branch started from, so branches of one prefix can be compared."""
    norms = {"obs": begun.obs_norm.state_dict(), "goal": begun.goal_norm.state_dict()}
    record = {
        "branch_from": str(cfg.branch_from),
        "epoch": begun.progress.epoch,
        "env_steps": begun.progress.env_steps,
        "updates": begun.progress.updates,
        "replay_episodes": int(begun.stats.episodes),
        "replay_transitions": int(begun.stats.transitions),
        "weights_sha256": fingerprint(begun.td3.state_dict()),
        "normalizer_sha256": fingerprint(norms),
    }
    run_files.write_json(Path(cfg.run_dir) / run_files.BRANCH_FILE, record)
    log.info(
        "branched from %s at epoch %d: replay %d episodes, networks %s",
        cfg.branch_from,
        record["epoch"],
        record["replay_episodes"],
        record["weights_sha256"][:12],
    )


# --- the handshake with the replay ---------------------------------------------------------


def check_replay(cfg: LearnerConfig, stats: ReplayStats) -> None:
    """Refuse to train against a replay that rewards transitions differently."""
    if stats.method != cfg.rewards.method or stats.dense_reward != cfg.rewards.dense_reward:
        raise RefusalError(
            f"the replay of run {cfg.run!r} runs method={stats.method!r} dense_reward={stats.dense_reward!r}, "
            f"this learner method={cfg.rewards.method!r} dense_reward={cfg.rewards.dense_reward!r}: start both with the same "
            "--method and --dense-reward"
        )
    if stats.env_id and stats.env_id != cfg.env:
        raise RefusalError(
            f"the replay of run {cfg.run!r} stores {stats.env_id} episodes, this learner trains {cfg.env}"
        )


def agree_on_phase(
    cfg: LearnerConfig, stats: ReplayStats, progress: Progress, run_method: Method, set_phase_fn: SetPhaseFn
) -> int:
    """The phase epoch from which batches are valid; tells a resumed switched run's phase
    to the replay again. Refuses a fresh learner on a replay in another phase."""
    if progress.switched:
        ack = set_phase_fn(SPARSE, run_method.recompute)
        log.info("resumed a switched run: replay phase is sparse again (phase_epoch %d)", ack.phase_epoch)
        return int(ack.phase_epoch)
    if stats.phase != progress.phase:
        raise RefusalError(
            f"the replay of run {cfg.run!r} is in phase {phase_name(stats.phase)} but this learner is in "
            f"{phase_name(progress.phase)} (not switched): restart the replay, or --resume the switched run"
        )
    return int(stats.phase_epoch)


def fingerprint(state: Any) -> str:
    """SHA-256 of a (nested) state of tensors and arrays: equal states, equal fingerprints."""
    digest = hashlib.sha256()

    def feed(value: Any) -> None:
        if isinstance(value, dict):
            for key in sorted(value, key=str):
                digest.update(str(key).encode())
                feed(value[key])
        elif isinstance(value, list | tuple):
            for item in value:
                feed(item)
        elif isinstance(value, torch.Tensor):
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(value, np.ndarray):
            digest.update(np.ascontiguousarray(value).tobytes())
        else:
            digest.update(repr(value).encode())

    feed(state)
    return digest.hexdigest()
