"""The learner service: TD3 on batches from the replay, weights broadcast, epochs with
evaluation and logs, the D2SR switch, checkpoints.

This file wires the parts and runs the training loop. The parts live beside it: `startup`
(the state to start from, the handshake, the parts built), `replay_client` (requests to the
replay), `feeder` (batches), `td3` (the maths), `switch` (when to switch and reset, and how),
`warmup` (warm-ups after resets, their ledger), `evaluation`, `reporting` (metrics.csv,
TensorBoard, the bus), `control` (switch/status requests), `progress` (counters), `checkpoint`.

Threads: Zenoh callbacks only queue work (control requests, eval results, sample replies);
everything that touches the networks, the normalisers or the counters runs on the training
thread, in `Learner.run`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import torch
import zenoh

from d2sr.core import checkpoint
from d2sr.core import run_dir as run_files
from d2sr.core.config import LearnerConfig, to_dict
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.methods import SPARSE, method, phase_name
from d2sr.core.networks import actor_to_proto
from d2sr.core.normalizer import Normalizer
from d2sr.core.python_logging import RateLimitedLogger
from d2sr.core.target_clip import TargetClip
from d2sr.core.transport import LatestValue, TransportError, process_ident
from d2sr.learner import resume_state, startup
from d2sr.learner.control import Control
from d2sr.learner.evaluation import Evaluator
from d2sr.learner.feeder import Feeder, RawBatch
from d2sr.learner.replay_client import ReplayClient
from d2sr.learner.reporting import EpochRow, EpochStats, Reporter
from d2sr.learner.startup import RefusalError, Start
from d2sr.learner.switch import AUTO_SWITCH_RETRY_S, Schedule, SwitchResult, reset_networks, switch_to_sparse
from d2sr.learner.td3 import TD3, BatchStager
from d2sr.learner.warmup import Warmups
from d2sr.v1.learner_pb2 import PolicyWeights

log = logging.getLogger("d2sr.learner")

EXIT_OK, EXIT_TRANSPORT, EXIT_REFUSED = 0, 1, 2
REASSERT_EVERY_S = 5.0


def run(cfg: LearnerConfig, session: zenoh.Session, stop: threading.Event) -> int:
    """Start up, then train until `cfg.switch.epochs` epochs are done or `stop` is set; the exit code."""
    replay = ReplayClient(session, Keys(cfg.run))
    try:
        begun = startup.start(cfg, session, replay, stop)
    except (checkpoint.CheckpointError, RefusalError) as err:
        log.error("refusing to start: %s", err)
        return EXIT_REFUSED
    except TransportError as err:
        log.error("refusing to start: the replay did not acknowledge the run's phase: %s", err)
        return EXIT_REFUSED
    if begun is None:
        return EXIT_OK
    return Learner(cfg, session, stop, replay, begun).run()


def train_step(
    raw: RawBatch,
    td3: TD3,
    obs_norm: Normalizer,
    goal_norm: Normalizer,
    target_clip: TargetClip,
    stager: BatchStager | None = None,
) -> dict[str, torch.Tensor]:
    """One TD3 update on a replay batch, its statistics (tensors on the device, `TD3.update`): the
    normalisers first learn from what the learner trains on (obs and goals after HER), and each
    row's TD target is clipped to the range of the reward that produced it. `stager` puts the
    batch on the device (the learner's own; None: one for this batch alone)."""
    obs_norm.update(raw.obs)
    goal_norm.update(raw.goal)
    low, high = target_clip.bounds(raw.reward_phase)
    stage = stager if stager is not None else BatchStager(td3.device)
    batch = stage(raw.obs, raw.goal, raw.action, raw.reward, raw.next_obs, low, high, obs_norm, goal_norm)
    return td3.update(batch)


class Learner:
    """The training loop, and what runs on its thread between two updates: control requests,
    the switch and resets, the re-assert of the phase, epoch ends, weights and checkpoints."""

    def __init__(
        self, cfg: LearnerConfig, session: zenoh.Session, stop: threading.Event, replay: ReplayClient, begun: Start
    ) -> None:
        keys = Keys(cfg.run)
        self.cfg = cfg
        self.stop = stop
        self.replay = replay
        self.spec = env_spec(cfg.env)
        self.method = method(cfg.rewards.method)
        self.run_dir = Path(cfg.run_dir)
        self.ckpt_path = checkpoint.path_in(self.run_dir)
        self.started_as = f" (branched from {cfg.branch_from})" if begun.branch else " (resumed)" if begun.state else ""
        """How this session began, for the log."""
        self.progress = begun.progress
        self.td3 = begun.td3
        self.stager = BatchStager(self.td3.device)
        """Puts each batch on the device (on CUDA through its two pinned buffers, made once)."""
        self.obs_norm, self.goal_norm = begun.obs_norm, begun.goal_norm
        self.target_clip = TargetClip.of(cfg.switch.target_clip, cfg.rewards.dense_reward, cfg.gamma)
        self.warmups = Warmups(cfg.switch.reset_warmup_updates, begun.warmup, replay.request_warmup)
        self.schedule = Schedule(cfg.switch, self.method)
        self.control = Control(keys.control, cfg)
        fresh = begun.state is None or begun.branch
        self.reporter = Reporter(cfg, session, keys.metrics, fresh=fresh, resumed_epoch=self.progress.epoch)
        if (pending := self.progress.pending_trigger) and self.reporter.trigger_of(self.progress.epoch) == pending:
            self.progress.take_trigger()  # a reset's checkpoint kept it pending; its epoch's row was written after
        self.feeder = Feeder(
            session, keys.replay_sample, self.spec, cfg.batch_size, cfg.prefetch, self.progress.phase,
            begun.min_phase_epoch, learner_start=begun.learner_start,
            ratio_updates=lambda: self.progress.updates - self.warmups.ledger.updates,
        )  # fmt: skip
        self.weights = LatestValue(session, keys.weights)
        self.evaluator = Evaluator(session, keys, cfg.eval_timeout_s)
        self.queryable = session.declare_queryable(keys.control, self.control.on_query, complete=True)
        # The token last: whoever sees the learner alive (`d2sr switch`, `d2sr status`) finds its
        # control queryable declared before it.
        self.token = session.liveliness().declare_token(keys.alive("learner", process_ident()))
        self._rlog = RateLimitedLogger(log)
        self._session_start = begun.started
        self._first_epoch_episodes = self.progress.episodes - begun.caught_up
        """Where the first epoch row of this start counts its episodes from: the checkpoint's count."""
        self._last_reassert = -math.inf

    # --- the run -------------------------------------------------------------------------

    def run(self) -> int:
        """Train until the epochs are done or `stop` is set, then checkpoint; undeclares all on the way out."""
        cfg = self.cfg
        try:
            self.warmups.resume("the restart")
            self.feeder.start()
            self.publish_weights()
            log.info(
                "learner ready: run=%s env=%s method=%s phase=%s epoch=%d/%d batch=%d device=%s%s", cfg.run, cfg.env,
                cfg.rewards.method, phase_name(self.progress.phase), self.progress.epoch, cfg.switch.epochs,
                cfg.batch_size, cfg.device, self.started_as,
            )  # fmt: skip
            self._train()
            self.save_checkpoint()
            if (p := self.progress).epoch >= cfg.switch.epochs:
                log.info("finished %d epochs (%d updates, %d env steps)", cfg.switch.epochs, p.updates, p.env_steps)
            else:
                log.info("stopped at epoch %d; checkpoint written to %s", p.epoch, self.ckpt_path)
            return EXIT_OK
        finally:
            self.queryable.undeclare()
            self.control.refuse_pending(self.progress, "the learner is stopping")
            self.feeder.stop()
            self.evaluator.close()
            self.weights.undeclare()
            self.reporter.close()
            self.token.undeclare()

    def _train(self) -> None:
        cfg, p = self.cfg, self.progress
        epoch = EpochStats(self.feeder.wait_s, self._first_epoch_episodes)
        while not self.stop.is_set() and p.epoch < cfg.switch.epochs:
            self._serve_control(allow_switch=True)
            self._maybe_auto_switch()
            self._maybe_reassert_phase()
            raw = self.feeder.get(timeout_s=0.05)
            if raw is None:
                continue
            metrics = train_step(raw, self.td3, self.obs_norm, self.goal_norm, self.target_clip, self.stager)
            p.updates += 1
            self.warmups.count_batch(raw.warmup, raw.warmup_grant)
            epoch.add(metrics, warmup=raw.warmup)
            if p.updates % cfg.weights_every == 0:
                self.publish_weights()
            p.observe_replay(raw.inserted_episodes, raw.inserted_transitions)
            p.observe_quality(raw.quality)
            while p.epoch < cfg.switch.epochs and p.epoch_done(cfg.episodes_per_epoch) and not self.stop.is_set():
                p.epoch += 1
                self._end_epoch(epoch.summary(self.feeder.wait_s, p.episodes))
                epoch = EpochStats(self.feeder.wait_s, p.episodes)  # the eval's wait is not the feeder's

    # --- weights, epochs, checkpoints ----------------------------------------------------

    def publish_weights(self) -> None:
        """The actor and the normalisers to the actors (and late joiners), under a new version."""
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
        resume_state.write_version(self.run_dir, p.weights_version)

    def _end_epoch(self, summary: dict[str, float]) -> None:
        """Epoch `progress.epoch` has ended (`summary`: its updates): test, trigger, report, checkpoint."""
        p, cfg = self.progress, self.cfg
        self.publish_weights()  # test the policy as it is at the epoch end
        test_start = time.monotonic()
        outcome = self.evaluator.evaluate(
            p.epoch,
            p.weights_version,
            cfg.eval_episodes,
            idle=lambda: self._serve_control(allow_switch=False),
            stop=self.stop.is_set,
        )
        test_s = time.monotonic() - test_start  # what the test episodes cost the epoch
        if not math.isnan(outcome.success_rate):
            p.last_test_success = outcome.success_rate
        p.success_history.append(outcome.success_rate)
        p.distance_history.append(outcome.final_distance)
        # The row describes the epoch as trained; `trigger` says what fired at its end.
        phase, switched, resets = p.phase, p.switched, p.resets
        quality: dict[str, int | None] = {**p.epoch_quality()}
        if not self.spec.has_object:  # nothing to move: left out, not counted as 0
            quality.update(moved_episodes=None, epoch_moved=None)
        due = self.schedule.at_epoch_end(p, time.monotonic())
        if due is not None and due.action == "switch":
            self._switch_by_trigger(due.reason)  # one the replay does not acknowledge: `_maybe_auto_switch`
        elif due is not None:
            self._reset(due.reason)
        row = EpochRow(
            epoch=p.epoch,
            env_steps=p.env_steps,
            episodes=p.episodes,
            updates=p.updates,
            test_success=outcome.success_rate,
            test_final_distance=outcome.final_distance,
            **summary,
            phase=phase_name(phase),
            switched=int(switched),
            resets=resets,
            trigger=p.take_trigger(),  # what fired at this epoch's end, or since the last one
            wall_time_s=self.wall_time_s(),
            test_s=test_s,
            weights_version=p.weights_version,
            **quality,  # type: ignore[arg-type]
            warmup_updates=self.warmups.ledger.updates,
            service_restarts=len(run_files.service_restarts(self.run_dir)),
        )
        self.control.last_epoch = self.reporter.epoch(row, phase)
        self.save_checkpoint()

    def wall_time_s(self) -> float:
        return self.progress.wall_time_s + (time.monotonic() - self._session_start)

    def save_checkpoint(self) -> None:
        """Everything a resumed run needs (`d2sr.core.checkpoint`, RNG states from `resume_state`); the ledger apart from the counters."""
        progress = self.progress.state_dict()
        progress["wall_time_s"] = self.wall_time_s()
        checkpoint.save(
            self.ckpt_path,
            {
                "method": self.cfg.rewards.method,
                "env_id": self.cfg.env,
                "config": to_dict(self.cfg),
                "td3": self.td3.state_dict(),
                "obs_norm": self.obs_norm.state_dict(),
                "goal_norm": self.goal_norm.state_dict(),
                "progress": progress,
                "warmup": self.warmups.ledger.state_dict(),
                "rng": resume_state.rng_state(self.td3.device),
            },
        )

    # --- between two updates: the switch, resets, the phase, control ----------------------

    def do_switch(self, why: str = "an operator's d2sr switch") -> SwitchResult:
        """The switch and reset, whoever asks (a trigger says `why`); recorded for the `trigger`
        column of the epoch it ends or falls in."""
        result = switch_to_sparse(
            self.method, self.progress, self.td3, self.feeder, self.replay.set_phase, self.publish_weights,
            self.warmups.after_reset,
        )  # fmt: skip
        if result.ok:
            self.progress.record(f"switch: {why}")
            self.save_checkpoint()  # a crash right after must not reset a second time
        return result

    def _switch_by_trigger(self, reason: str) -> SwitchResult:
        log.info("switching to the sparse reward: %s", reason)
        return self.do_switch(reason)

    def _reset(self, reason: str) -> None:
        """A repeated reset after the switch (the sparse phase plateaued)."""
        p = self.progress
        warmed = reset_networks(p, self.td3, self.warmups.after_reset)
        self.publish_weights()
        p.record(f"reset {p.resets}: {reason}")
        self.save_checkpoint()  # a crash right after must not reset once more
        log.info("reset %d: %s%s", p.resets, reason, warmed)

    def _maybe_auto_switch(self) -> None:
        """A switch due before any epoch ends here (a branch starting at its switch epoch), or
        one the replay did not acknowledge at the epoch's end, retried."""
        reason = self.schedule.switch_retry(self.progress, time.monotonic())
        if reason is not None and not (result := self._switch_by_trigger(reason)).ok:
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
            ack = self.replay.set_phase(SPARSE, self.method.recompute)
        except TransportError as err:
            log.warning("could not set the replay's phase: %s", err)
            return
        self.feeder.expect(SPARSE, int(ack.phase_epoch))
        self.warmups.resume("the replay's restart")

    def _serve_control(self, allow_switch: bool) -> None:
        self.control.serve(self.progress, self.do_switch, self._status_line, allow_switch=allow_switch)

    def _status_line(self) -> str:
        p = self.progress
        return (
            f"epoch {p.epoch}/{self.cfg.switch.epochs}, {p.updates} updates, {p.env_steps} env steps, phase "
            f"{phase_name(p.phase)}, switched={p.switched}, weights v{p.weights_version}, "
            f"{self.feeder.queued} batches queued; rejected: {self.control.rejected} control requests, "
            f"{self.feeder.counts['bad_batch']} sample batches, {self.evaluator.rejected} eval results"
            f"{self.warmups.status()}"
        )
