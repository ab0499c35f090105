"""The learner service: TD3 on batches from the replay, weights broadcast, epochs with
evaluation and logs, the D2SR switch, checkpoints.

Threads: Zenoh callbacks only queue work (control requests, eval results, sample replies);
everything that touches the networks, the normalisers or the counters runs on the training
thread, in `run`.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import queue
import random
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from d2sr.core import codec
from d2sr.core.config import LearnerConfig, to_dict
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.logs import RateLimitedLog
from d2sr.core.methods import SPARSE, method, phase_name
from d2sr.core.networks import actor_to_proto
from d2sr.core.normalizer import Normalizer
from d2sr.core.target_clip import TargetClip
from d2sr.core.transport import LatestValue, TransportError, query_one, reliable_publisher
from d2sr.learner import checkpoint
from d2sr.learner.evaluation import Evaluator
from d2sr.learner.feeder import Feeder, RawBatch
from d2sr.learner.progress import Progress
from d2sr.learner.switch import SwitchResult, refusal, switch_to_sparse
from d2sr.learner.td3 import TD3, TD3Params, make_batch
from d2sr.v1.learner_pb2 import ControlReply, ControlRequest, LearnerMetrics, PolicyWeights
from d2sr.v1.replay_pb2 import ReplayStats, SetPhase

log = logging.getLogger("d2sr.learner")

EXIT_OK, EXIT_TRANSPORT, EXIT_REFUSED = 0, 1, 2
SET_PHASE_TIMEOUT_S = 5.0
SET_PHASE_ATTEMPTS = 3
REASSERT_EVERY_S = 5.0
AUTO_SWITCH_RETRY_S = 5.0
MAX_CONTROL_BYTES = 4096

CSV_FIELDS = (
    "epoch",
    "env_steps",
    "episodes",
    "updates",
    "test_success",
    "test_final_distance",
    "critic_loss",
    "actor_loss",
    "mean_q",
    "phase",
    "switched",
    "wait_share",
    "updates_per_s",
    "updates_per_episode",
    "wall_time_s",
    "weights_version",
)


class RefusalError(Exception):
    """A start-up check failed; the message says why (exit 2)."""


def td3_params(cfg: LearnerConfig) -> TD3Params:
    return TD3Params(
        gamma=cfg.gamma,
        polyak=cfg.polyak,
        actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr,
        policy_delay=cfg.policy_delay,
        target_noise=cfg.target_noise,
        target_noise_clip=cfg.target_noise_clip,
        action_l2=cfg.action_l2,
    )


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


class EpochStats:
    """Running sums of one epoch's updates."""

    def __init__(self, wait_s: float, episodes: int) -> None:
        self.start = time.monotonic()
        self.start_wait_s = wait_s
        self.start_episodes = episodes
        self.updates = 0
        self.critic_loss = 0.0
        self.actor_loss = 0.0
        self.actor_updates = 0
        self.mean_q = 0.0

    def add(self, metrics: dict[str, float]) -> None:
        self.updates += 1
        self.critic_loss += metrics["critic_loss"]
        self.mean_q += metrics["mean_q"]
        if not math.isnan(metrics["actor_loss"]):
            self.actor_loss += metrics["actor_loss"]
            self.actor_updates += 1

    def summary(self, wait_s: float, episodes: int) -> dict[str, float]:
        elapsed = max(time.monotonic() - self.start, 1e-9)
        new_episodes = episodes - self.start_episodes
        return {
            "updates_per_episode": self.updates / new_episodes if new_episodes > 0 else math.nan,
            "critic_loss": self.critic_loss / self.updates if self.updates else math.nan,
            "actor_loss": self.actor_loss / self.actor_updates if self.actor_updates else math.nan,
            "mean_q": self.mean_q / self.updates if self.updates else math.nan,
            "wait_share": min(1.0, (wait_s - self.start_wait_s) / elapsed),
            "updates_per_s": self.updates / elapsed,
        }


class Learner:
    def __init__(self, cfg: LearnerConfig, session: zenoh.Session, stop: threading.Event) -> None:
        self.cfg = cfg
        self.session = session
        self.stop = stop
        self.keys = Keys(cfg.run)
        self.spec = env_spec(cfg.env)
        self.method = method(cfg.method)
        self.device = torch.device(cfg.device)
        self.run_dir = Path(cfg.run_dir)
        self.ckpt_path = checkpoint.path_in(self.run_dir)
        self._control: queue.Queue[tuple[zenoh.Query, ControlRequest]] = queue.Queue()
        self._rlog = RateLimitedLog(log)
        self._session_start = time.monotonic()
        self._last_reassert = -math.inf
        self._last_auto_switch_try = -math.inf
        self.control_rejected = 0

    # --- start-up ------------------------------------------------------------------------

    def _wait_for_replay(self) -> ReplayStats | None:
        """The replay's stats, retrying (and saying so) until a replay answers or we are stopped."""
        last_log = -math.inf
        while not self.stop.is_set():
            try:
                return codec.parse(ReplayStats, query_one(self.session, self.keys.replay_stats, timeout_s=2.0))
            except (TransportError, codec.CodecError) as err:
                if time.monotonic() - last_log >= 10.0:
                    log.info("waiting for a replay on run %r (%s)", self.cfg.run, err)
                    last_log = time.monotonic()
                self.stop.wait(0.5)
        return None

    def _set_phase(self, phase: int, recompute: bool) -> ReplayStats:
        """SetPhase to the replay and its acknowledgement, retried; TransportError if it never comes."""
        payload = SetPhase(phase=phase, recompute=recompute).SerializeToString()  # type: ignore[arg-type]
        last: Exception | None = None
        for attempt in range(1, SET_PHASE_ATTEMPTS + 1):
            try:
                return codec.parse(
                    ReplayStats, query_one(self.session, self.keys.replay_phase, payload, SET_PHASE_TIMEOUT_S)
                )
            except (TransportError, codec.CodecError) as err:
                last = err
                log.warning(
                    "SetPhase(%s) attempt %d/%d failed: %s", phase_name(phase), attempt, SET_PHASE_ATTEMPTS, err
                )
        raise TransportError(str(last))

    def _build(self, stats: ReplayStats, state: dict[str, Any] | None) -> None:
        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
        self.progress = Progress.from_state(state["progress"]) if state else Progress(phase=self.method.initial_phase)
        self.target_clip = TargetClip.of(cfg.target_clip, cfg.dense_reward, cfg.gamma)
        self.td3 = TD3(
            self.spec.obs_dim, self.spec.goal_dim, self.spec.act_dim, cfg.hidden_sizes, td3_params(cfg), self.device
        )
        self.obs_norm = Normalizer(self.spec.obs_dim, cfg.norm_eps, cfg.norm_clip)
        self.goal_norm = Normalizer(self.spec.goal_dim, cfg.norm_eps, cfg.norm_clip)
        if state:
            self.td3.load_state_dict(state["td3"])
            self.obs_norm.load_state_dict(state["obs_norm"])
            self.goal_norm.load_state_dict(state["goal_norm"])
            checkpoint.set_rng_state(state["rng"])
        # Versions published after the last checkpoint (a kill -9), or by an earlier learner of
        # this run directory that actors still remember, stay below the ones published now.
        self.progress.weights_version = max(self.progress.weights_version, checkpoint.read_version(self.run_dir))
        self.progress.rebase(stats.inserted_episodes, stats.inserted_transitions)

    def _agree_on_phase(self, stats: ReplayStats) -> int:
        """The phase epoch from which batches are valid; tells a resumed switched run's phase
        to the replay again. Refuses a fresh learner on a replay in another phase."""
        if self.progress.switched:
            ack = self._set_phase(SPARSE, self.method.recompute)
            log.info("resumed a switched run: replay phase is sparse again (phase_epoch %d)", ack.phase_epoch)
            return int(ack.phase_epoch)
        if stats.phase != self.progress.phase:
            raise RefusalError(
                f"the replay of run {self.cfg.run!r} is in phase {phase_name(stats.phase)} but this learner is in "
                f"{phase_name(self.progress.phase)} (not switched): restart the replay, or --resume the switched run"
            )
        return int(stats.phase_epoch)

    def _initial_state(self) -> tuple[dict[str, Any] | None, bool]:
        """(checkpoint to start from, whether it is a prefix's): this run's own with --resume, else
        the prefix's with --branch-from, else none. A branch shares everything with its prefix
        but the method, so only the method may differ."""
        cfg = self.cfg
        if cfg.resume and (cfg.branch_from is None or self.ckpt_path.is_file()):
            state = checkpoint.load(self.ckpt_path)
            _check_checkpoint(cfg, state, self.ckpt_path)
            return state, False
        if cfg.branch_from is None:
            return None, False
        path = checkpoint.path_in(cfg.branch_from)
        state = checkpoint.load(path)
        _check_checkpoint(cfg, state, path, branch=True)
        return state, True

    def _record_branch(self, stats: ReplayStats) -> None:
        """branch.json: what this branch started from, so branches of one prefix can be compared."""
        record = {
            "branch_from": str(self.cfg.branch_from),
            "epoch": self.progress.epoch,
            "env_steps": self.progress.env_steps,
            "updates": self.progress.updates,
            "replay_episodes": int(stats.episodes),
            "replay_transitions": int(stats.transitions),
            "weights_sha256": checkpoint.fingerprint(self.td3.state_dict()),
            "normalizer_sha256": checkpoint.fingerprint(
                {"obs": self.obs_norm.state_dict(), "goal": self.goal_norm.state_dict()}
            ),
        }
        (self.run_dir / "branch.json").write_text(json.dumps(record, indent=2) + "\n")
        log.info(
            "branched from %s at epoch %d: replay %d episodes, networks %s",
            self.cfg.branch_from,
            record["epoch"],
            record["replay_episodes"],
            record["weights_sha256"][:12],
        )

    # --- the run -------------------------------------------------------------------------

    def run(self) -> int:
        cfg = self.cfg
        try:
            state, branch = self._initial_state()
            stats = self._wait_for_replay()
            if stats is None:
                return EXIT_OK
            check_replay(cfg, stats)
            self._build(stats, state)
            min_epoch = self._agree_on_phase(stats)
        except (checkpoint.CheckpointError, RefusalError) as err:
            log.error("refusing to start: %s", err)
            return EXIT_REFUSED
        except TransportError as err:
            log.error("refusing to start: the replay did not acknowledge the run's phase: %s", err)
            return EXIT_REFUSED

        self.run_dir.mkdir(parents=True, exist_ok=True)
        if branch:
            self._record_branch(stats)
        old_csv = self.run_dir / "metrics.csv"
        if (state is None or branch) and old_csv.exists():
            # A fresh run must not append to an earlier run's rows (a resumed one does).
            kept = old_csv.with_name(f"metrics.{time.strftime('%Y%m%d-%H%M%S')}.csv")
            old_csv.rename(kept)
            log.warning("fresh start in %s (no --resume): earlier metrics kept as %s", self.run_dir, kept.name)
        self.feeder = Feeder(
            self.session,
            self.keys.replay_sample,
            self.spec,
            cfg.batch_size,
            cfg.prefetch,
            self.progress.phase,
            min_epoch,
        )
        token = self.session.liveliness().declare_token(self.keys.alive("learner", "0"))
        self.weights = LatestValue(self.session, self.keys.weights)
        self.metrics_pub = reliable_publisher(self.session, self.keys.metrics)
        self.evaluator = Evaluator(self.session, self.keys, cfg.eval_timeout_s)
        queryable = self.session.declare_queryable(self.keys.control, self._on_control, complete=True)
        self.tb = _summary_writer(self.run_dir / "tb")
        try:
            self.feeder.start()
            self.publish_weights()
            log.info(
                "learner ready: run=%s env=%s method=%s phase=%s epoch=%d/%d batch=%d device=%s%s",
                cfg.run,
                cfg.env,
                cfg.method,
                phase_name(self.progress.phase),
                self.progress.epoch,
                cfg.epochs,
                cfg.batch_size,
                cfg.device,
                f" (branched from {cfg.branch_from})" if branch else " (resumed)" if state else "",
            )
            self._train()
            self.save_checkpoint()
            if self.progress.epoch >= cfg.epochs:
                log.info(
                    "finished %d epochs (%d updates, %d env steps)",
                    cfg.epochs,
                    self.progress.updates,
                    self.progress.env_steps,
                )
            else:
                log.info("stopped at epoch %d; checkpoint written to %s", self.progress.epoch, self.ckpt_path)
            return EXIT_OK
        finally:
            queryable.undeclare()
            self._refuse_pending("the learner is stopping")
            self.feeder.stop()
            self.evaluator.close()
            self.weights.undeclare()
            self.metrics_pub.undeclare()
            token.undeclare()
            if self.tb is not None:
                self.tb.close()

    def _train(self) -> None:
        cfg = self.cfg
        self.epoch_stats = EpochStats(self.feeder.wait_s, self.progress.episodes)
        while not self.stop.is_set() and self.progress.epoch < cfg.epochs:
            self._serve_control(allow_switch=True)
            self._maybe_auto_switch()
            self._maybe_reassert_phase()
            batch = self.feeder.get(timeout_s=0.05)
            if batch is None:
                continue
            self._update(batch)
            self.progress.observe_replay(batch.inserted_episodes, batch.inserted_transitions)
            while (
                self.progress.epoch < cfg.epochs
                and self.progress.episodes >= (self.progress.epoch + 1) * cfg.episodes_per_epoch
                and not self.stop.is_set()
            ):
                self._end_epoch()

    def _update(self, raw: RawBatch) -> None:
        # The normalisers learn from what the learner trains on (obs and goals after HER).
        self.obs_norm.update(raw.obs)
        self.goal_norm.update(raw.goal)
        low, high = self.target_clip.bounds(raw.reward_phase)
        batch = make_batch(
            raw.obs,
            raw.goal,
            raw.action,
            raw.reward,
            raw.next_obs,
            low,
            high,
            self.obs_norm,
            self.goal_norm,
            self.device,
        )
        metrics = self.td3.update(batch)
        self.progress.updates += 1
        self.epoch_stats.add(metrics)
        if self.progress.updates % self.cfg.weights_every == 0:
            self.publish_weights()

    # --- weights, epochs, metrics, checkpoints ---------------------------------------------

    def publish_weights(self) -> None:
        p = self.progress
        p.weights_version += 1
        weights = PolicyWeights(
            run=self.cfg.run,
            env_id=self.cfg.env,
            version=p.weights_version,
            phase=p.phase,  # type: ignore[arg-type]
            updates=p.updates,
            resets=p.resets,
            published_unix_s=time.time(),
        )
        actor_to_proto(self.td3.actor, weights)
        weights.observation_normalizer.CopyFrom(self.obs_norm.to_proto())
        weights.goal_normalizer.CopyFrom(self.goal_norm.to_proto())
        self.weights.put(weights.SerializeToString())
        checkpoint.write_version(self.run_dir, p.weights_version)

    def _end_epoch(self) -> None:
        p, cfg = self.progress, self.cfg
        p.epoch += 1
        summary = self.epoch_stats.summary(self.feeder.wait_s, p.episodes)
        self.publish_weights()  # test the policy as it is at the epoch end
        outcome = self.evaluator.evaluate(
            p.epoch,
            p.weights_version,
            cfg.eval_episodes,
            idle=lambda: self._serve_control(allow_switch=False),
            stop=self.stop.is_set,
        )
        if not math.isnan(outcome.success_rate):
            p.last_test_success = outcome.success_rate
        row = {
            "epoch": p.epoch,
            "env_steps": p.env_steps,
            "episodes": p.episodes,
            "updates": p.updates,
            "test_success": outcome.success_rate,
            "test_final_distance": outcome.final_distance,
            **summary,
            "phase": phase_name(p.phase),
            "switched": int(p.switched),
            "wall_time_s": self.wall_time_s(),
            "weights_version": p.weights_version,
        }
        self._log_epoch(row)
        log.info(
            "epoch %d/%d: env_steps=%d updates=%d test_success=%.2f dist=%.3f critic=%.4f actor=%.4f q=%.3f "
            "phase=%s wait=%.2f ups=%.1f",
            p.epoch,
            cfg.epochs,
            p.env_steps,
            p.updates,
            outcome.success_rate,
            outcome.final_distance,
            summary["critic_loss"],
            summary["actor_loss"],
            summary["mean_q"],
            row["phase"],
            summary["wait_share"],
            summary["updates_per_s"],
        )
        self.save_checkpoint()
        self.epoch_stats = EpochStats(self.feeder.wait_s, p.episodes)  # the eval's wait is not the feeder's

    def _log_epoch(self, row: dict[str, Any]) -> None:
        path = self.run_dir / "metrics.csv"
        new = not path.exists() or path.stat().st_size == 0
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self.tb is not None:
            for name in ("test_success", "test_final_distance", "critic_loss", "actor_loss", "mean_q", "wait_share"):
                self.tb.add_scalar(f"learner/{name}", row[name], row["env_steps"])
            self.tb.add_scalar("learner/updates_per_s", row["updates_per_s"], row["env_steps"])
            self.tb.add_scalar("learner/phase_sparse", float(self.progress.phase == SPARSE), row["env_steps"])
            self.tb.flush()
        metrics = LearnerMetrics(
            epoch=row["epoch"],
            env_steps=row["env_steps"],
            episodes=row["episodes"],
            updates=row["updates"],
            test_success=row["test_success"],
            critic_loss=row["critic_loss"],
            actor_loss=row["actor_loss"],
            mean_q=row["mean_q"],
            phase=self.progress.phase,  # type: ignore[arg-type]
            wait_share=row["wait_share"],
            wall_time_s=row["wall_time_s"],
            weights_version=row["weights_version"],
            updates_per_s=row["updates_per_s"],
            switched=self.progress.switched,
            method=self.cfg.method,
            run=self.cfg.run,
            test_final_distance=row["test_final_distance"],
        )
        self.metrics_pub.put(metrics.SerializeToString())

    def wall_time_s(self) -> float:
        return self.progress.wall_time_s + (time.monotonic() - self._session_start)

    def save_checkpoint(self) -> None:
        progress = self.progress.state_dict()
        progress["wall_time_s"] = self.wall_time_s()
        checkpoint.save(
            self.ckpt_path,
            {
                "method": self.cfg.method,
                "env_id": self.cfg.env,
                "config": to_dict(self.cfg),
                "td3": self.td3.state_dict(),
                "obs_norm": self.obs_norm.state_dict(),
                "goal_norm": self.goal_norm.state_dict(),
                "progress": progress,
                "rng": checkpoint.rng_state(),
            },
        )

    # --- the switch and the phase --------------------------------------------------------

    def do_switch(self) -> SwitchResult:
        result = switch_to_sparse(
            self.method, self.progress, self.td3, self.feeder, self._set_phase, self.publish_weights
        )
        if result.ok:
            self.save_checkpoint()  # a crash right after must not reset a second time
        return result

    def _maybe_auto_switch(self) -> None:
        cfg = self.cfg
        due = (
            self.method.switches
            and cfg.switch_epoch > 0
            and self.progress.epoch >= cfg.switch_epoch
            and not self.progress.switched
        )
        if not due or time.monotonic() - self._last_auto_switch_try < AUTO_SWITCH_RETRY_S:
            return
        self._last_auto_switch_try = time.monotonic()
        log.info("switch epoch %d reached: switching to the sparse reward", cfg.switch_epoch)
        result = self.do_switch()
        if not result.ok:
            log.error("automatic switch failed (retrying in %.0f s): %s", AUTO_SWITCH_RETRY_S, result.message)

    def _maybe_reassert_phase(self) -> None:
        """A replay that restarted comes back in its initial phase: tell it the run's phase again.
        (The few dense batches in flight at the switch are expected and only dropped.)"""
        if self.feeder.wrong_phase_since_expect <= self.feeder.prefetch:
            return
        if time.monotonic() - self._last_reassert < REASSERT_EVERY_S:
            return
        self._last_reassert = time.monotonic()
        if not self.progress.switched:
            self._rlog.warning(
                "phase_mismatch",
                "the replay sends batches of another phase than this learner's %s; dropping them",
                phase_name(self.progress.phase),
            )
            return
        log.warning("the replay sends dense batches after the switch (restarted?): setting its phase to sparse again")
        try:
            ack = self._set_phase(SPARSE, self.method.recompute)
        except TransportError as err:
            log.warning("could not set the replay's phase: %s", err)
            return
        self.feeder.expect(SPARSE, int(ack.phase_epoch))

    # --- control -------------------------------------------------------------------------

    def _on_control(self, query: zenoh.Query) -> None:
        """Zenoh thread: parse and queue; the training thread answers."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = codec.parse(ControlRequest, payload, max_bytes=MAX_CONTROL_BYTES)
        except codec.CodecError as err:
            self.control_rejected += 1
            self._rlog.warning(err.reason, "rejected a control request: %s", err)
            query.reply(self.keys.control, ControlReply(ok=False, message=f"{err.reason}: {err}").SerializeToString())
            return
        self._control.put((query, request))

    def _refuse_pending(self, why: str) -> None:
        while True:
            try:
                query, _ = self._control.get_nowait()
            except queue.Empty:
                return
            query.reply(self.keys.control, self._reply(False, why, reset_done=False).SerializeToString())

    def _serve_control(self, allow_switch: bool) -> None:
        deferred: list[tuple[zenoh.Query, ControlRequest]] = []
        while True:
            try:
                query, request = self._control.get_nowait()
            except queue.Empty:
                break
            if request.command == "switch" and not allow_switch:
                deferred.append((query, request))  # after the evaluation in progress
                continue
            reply = self._answer(request)
            query.reply(self.keys.control, reply.SerializeToString())
            del query  # dropping the query finalises it for the asker
        for item in deferred:
            self._control.put(item)

    def _answer(self, request: ControlRequest) -> ControlReply:
        if request.command == "status":
            return self._reply(True, self._status_line())
        if request.command == "switch":
            reason = refusal(self.method, self.progress)
            if reason is not None:
                return self._reply(False, reason, reset_done=False)
            log.info("switch requested by an operator")
            result = self.do_switch()
            return self._reply(result.ok, result.message, reset_done=result.reset_done)
        return self._reply(False, f"unknown command {request.command!r}; use 'switch' or 'status'")

    def _status_line(self) -> str:
        p = self.progress
        return (
            f"epoch {p.epoch}/{self.cfg.epochs}, {p.updates} updates, {p.env_steps} env steps, phase "
            f"{phase_name(p.phase)}, switched={p.switched}, weights v{p.weights_version}, "
            f"{self.feeder.queued} batches queued; rejected: {self.control_rejected} control requests, "
            f"{self.feeder.counts['bad_batch']} sample batches, {self.evaluator.rejected} eval results"
        )

    def _reply(self, ok: bool, message: str, reset_done: bool | None = None) -> ControlReply:
        p = self.progress
        return ControlReply(
            ok=ok,
            message=message,
            phase=p.phase,  # type: ignore[arg-type]
            env_steps=p.env_steps,
            updates=p.updates,
            reset_done=(p.resets > 0) if reset_done is None else reset_done,
            epoch=p.epoch,
            test_success=p.last_test_success,
            weights_version=p.weights_version,
            method=self.cfg.method,
            env_id=self.cfg.env,
            switched=p.switched,
        )


def _check_checkpoint(cfg: LearnerConfig, state: dict[str, Any], path: Path, *, branch: bool = False) -> None:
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


def _summary_writer(path: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a dependency; keep training if it is broken
        log.warning("tensorboard is not importable: no TensorBoard events")
        return None
    return SummaryWriter(str(path))
