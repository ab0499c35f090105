"""The learner's start-up: the state it starts from (nothing, its own checkpoint with
--resume, a prefix's with --branch-from), and the handshake with the replay (wait for it,
check it rewards as this learner expects, agree on the reward phase).

`set_phase` is also how the switch and the re-assert after a replay restart tell the
replay its phase.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from d2sr.core import codec
from d2sr.core import run_dir as run_files
from d2sr.core.config import LearnerConfig
from d2sr.core.keys import Keys
from d2sr.core.methods import SPARSE, Method, method, phase_name
from d2sr.core.normalizer import Normalizer
from d2sr.core.transport import TransportError, query_one
from d2sr.learner import checkpoint
from d2sr.learner.progress import Progress
from d2sr.learner.switch import SetPhaseFn
from d2sr.learner.td3 import TD3
from d2sr.v1.replay_pb2 import ReplayStats, SetPhase, Warmup

log = logging.getLogger("d2sr.learner")

SET_PHASE_TIMEOUT_S = 5.0
SET_PHASE_ATTEMPTS = 3


class RefusalError(Exception):
    """A start-up check failed; the message says why (exit 2)."""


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
    same = [("env", cfg.env), ("hidden_sizes", list(cfg.hidden_sizes)), ("dense_reward", cfg.dense_reward)]
    if not branch:
        same.append(("method", cfg.method))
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
        if method(cfg.method).initial_phase != progress.get("phase"):
            raise RefusalError(
                f"--branch-from: method {cfg.method!r} does not start in the prefix's phase "
                f"{phase_name(progress.get('phase', 0))}: it cannot continue that run"
            )


def record_branch(
    cfg: LearnerConfig, stats: ReplayStats, progress: Progress, td3: TD3, obs_norm: Normalizer, goal_norm: Normalizer
) -> None:
    """branch.json: what this branch started from, so branches of one prefix can be compared."""
    record = {
        "branch_from": str(cfg.branch_from),
        "epoch": progress.epoch,
        "env_steps": progress.env_steps,
        "updates": progress.updates,
        "replay_episodes": int(stats.episodes),
        "replay_transitions": int(stats.transitions),
        "weights_sha256": checkpoint.fingerprint(td3.state_dict()),
        "normalizer_sha256": checkpoint.fingerprint({"obs": obs_norm.state_dict(), "goal": goal_norm.state_dict()}),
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


def wait_for_replay(session: zenoh.Session, cfg: LearnerConfig, stop: threading.Event) -> ReplayStats | None:
    """The replay's stats, retrying (and saying so) until a replay answers or we are stopped."""
    key = Keys(cfg.run).replay_stats
    last_log = -math.inf
    while not stop.is_set():
        try:
            return codec.parse(ReplayStats, query_one(session, key, timeout_s=2.0))
        except (TransportError, codec.CodecError) as err:
            if time.monotonic() - last_log >= 10.0:
                log.info("waiting for a replay on run %r (%s)", cfg.run, err)
                last_log = time.monotonic()
            stop.wait(0.5)
    return None


def check_replay(cfg: LearnerConfig, stats: ReplayStats) -> None:
    """Refuse to train against a replay that rewards transitions differently."""
    if stats.method != cfg.method or stats.dense_reward != cfg.dense_reward:
        raise RefusalError(
            f"the replay of run {cfg.run!r} runs method={stats.method!r} dense_reward={stats.dense_reward!r}, "
            f"this learner method={cfg.method!r} dense_reward={cfg.dense_reward!r}: start both with the same "
            "--method and --dense-reward"
        )
    if stats.env_id and stats.env_id != cfg.env:
        raise RefusalError(
            f"the replay of run {cfg.run!r} stores {stats.env_id} episodes, this learner trains {cfg.env}"
        )


def set_phase(session: zenoh.Session, key: str, phase: int, recompute: bool) -> ReplayStats:
    """SetPhase to the replay and its acknowledgement, retried; TransportError if it never comes."""
    payload = SetPhase(phase=phase, recompute=recompute).SerializeToString()  # type: ignore[arg-type]
    return _acknowledged(session, key, payload, f"SetPhase({phase_name(phase)})", SET_PHASE_ATTEMPTS)


def request_warmup(session: zenoh.Session, key: str, updates: int, grant: int) -> ReplayStats:
    """Warmup(updates, grant) to the replay and its acknowledgement; TransportError if it never
    comes (a warm-up is not retried: one given late would pause actors in the middle of the phase)."""
    payload = Warmup(updates=updates, grant=grant).SerializeToString()
    return _acknowledged(session, key, payload, f"Warmup({updates}, grant {grant})", 1)


def _acknowledged(session: zenoh.Session, key: str, payload: bytes, what: str, attempts: int) -> ReplayStats:
    """A request to the replay and its ReplayStats acknowledgement, tried `attempts` times;
    TransportError if none comes."""
    last: Exception | None = None
    for attempt in range(1, attempts + 1):
        try:
            return codec.parse(ReplayStats, query_one(session, key, payload, SET_PHASE_TIMEOUT_S))
        except (TransportError, codec.CodecError) as err:
            last = err
            log.warning("%s attempt %d/%d failed: %s", what, attempt, attempts, err)
    raise TransportError(str(last))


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
