"""The learner service: TD3 on batches from the replay, weights broadcast, epochs with
evaluation and logs, the D2SR switch, checkpoints.

This file is the wiring, the training loop and the switch glue; the roles it wires live
beside it: `startup` (initial state, the handshake with the replay), `feeder` (batches),
`td3` (the maths), `evaluation`, `reporting` (metrics.csv, TensorBoard, the bus),
`control` (switch/status requests), `switch` (the switch itself), `checkpoint`.

Threads: Zenoh callbacks only queue work (control requests, eval results, sample replies);
everything that touches the networks, the normalisers or the counters runs on the training
thread, in `run`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from d2sr.core.config import LearnerConfig, to_dict
from d2sr.core.envs import env_spec
from d2sr.core.keys import Keys
from d2sr.core.logs import RateLimitedLog
from d2sr.core.methods import DENSE, SPARSE, method, phase_name
from d2sr.core.networks import actor_to_proto
from d2sr.core.normalizer import Normalizer
from d2sr.core.target_clip import TargetClip
from d2sr.core.transport import LatestValue, Rivals, TransportError, process_ident
from d2sr.core.trigger import PlateauRule, SamplesRule, reset_reason, switch_reason
from d2sr.learner import checkpoint, startup
from d2sr.learner.control import Control
from d2sr.learner.evaluation import Evaluator
from d2sr.learner.feeder import Feeder, RawBatch
from d2sr.learner.progress import Progress
from d2sr.learner.reporting import EpochStats, Reporter
from d2sr.learner.startup import RefusalError
from d2sr.learner.switch import SwitchResult, switch_to_sparse
from d2sr.learner.td3 import TD3, TD3Params, make_batch
from d2sr.v1.learner_pb2 import PolicyWeights
from d2sr.v1.replay_pb2 import ReplayStats

log = logging.getLogger("d2sr.learner")

EXIT_OK, EXIT_TRANSPORT, EXIT_REFUSED = 0, 1, 2
REASSERT_EVERY_S = 5.0
AUTO_SWITCH_RETRY_S = 5.0


class Learner:
    def __init__(self, cfg: LearnerConfig, session: zenoh.Session, stop: threading.Event) -> None:
        self.cfg = cfg
        self.session = session
        self.stop = stop
        self.keys = Keys(cfg.run)
        self.spec = env_spec(cfg.env)
        self.method = method(cfg.method)
        if cfg.reset_warmup_updates and not self.method.reset:
            # Not refused: a --sweep over it reaches every variant of an experiment, Sparse's too.
            log.warning(
                "reset_warmup_updates %d has no effect: method %s never resets its networks",
                cfg.reset_warmup_updates,
                cfg.method,
            )
        self.device = torch.device(cfg.device)
        self.run_dir = Path(cfg.run_dir)
        self.ckpt_path = checkpoint.path_in(self.run_dir)
        self.control = Control(self.keys.control, cfg)
        self.plateau = PlateauRule(cfg.plateau_delta, cfg.plateau_epochs, cfg.plateau_indicator, cfg.plateau_smooth)
        self.samples = SamplesRule(cfg.switch_samples, cfg.switch_samples_kind)
        self.reset_plateau = dataclasses.replace(self.plateau, epochs=cfg.reset_plateau_epochs or cfg.plateau_epochs)
        self._rlog = RateLimitedLog(log)
        self._session_start = time.monotonic()
        self._last_reassert = -math.inf
        self._last_auto_switch_try = -math.inf
        self._samples_at_epoch_end: int | None = None
        """The samples trigger's count at the last epoch's end: it is judged there, as the others are."""

    # --- start-up ------------------------------------------------------------------------

    def _build(self, stats: ReplayStats, state: dict[str, Any] | None) -> None:
        """Networks, normalisers and counters: fresh from the seed, or as `state` holds them."""
        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)
        self.progress = Progress.from_state(state["progress"]) if state else Progress(phase=self.method.initial_phase)
        self.target_clip = TargetClip.of(cfg.target_clip, cfg.dense_reward, cfg.gamma)
        self.td3 = TD3(
            self.spec.obs_dim, self.spec.goal_dim, self.spec.act_dim, cfg.hidden_sizes, TD3Params.of(cfg), self.device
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
        self.progress.observe_quality(stats.quality)
        if not state and (
            prefill := self.progress.start_prefill(
                int(stats.min_size_to_sample), int(stats.transitions), self.spec.episode_steps
            )
        ):
            log.info(
                "prefill: the replay's first %d episodes fill it to its minimum size (%d transitions) and are "
                "owed no updates; epoch 1 counts %d episodes after them",
                prefill,
                stats.min_size_to_sample,
                cfg.episodes_per_epoch,
            )

    def _set_phase(self, phase: int, recompute: bool) -> ReplayStats:
        return startup.set_phase(self.session, self.keys.replay_phase, phase, recompute)

    def _warm_up(self) -> str:
        """Right after a reset: ask the replay for the warm-up updates (none: ""); what happened,
        for the log line. A replay that does not answer costs the warm-up, not the run."""
        updates = self.cfg.reset_warmup_updates
        if updates <= 0:
            return ""
        if not self._grant_warmup(updates):
            return ", warm-up not granted"
        log.info("warm-up: %d updates on the kept buffer, actors paused meanwhile", updates)
        return f", warm-up of {updates} updates"

    def _grant_warmup(self, updates: int) -> bool:
        """Ask the replay for `updates` warm-up updates; owed (and checkpointed) until their
        batches arrive. False, and nothing owed, if it does not grant them."""
        grant = self.progress.next_warmup_grant()
        try:
            startup.request_warmup(self.session, self.keys.replay_warmup, updates, grant)
        except TransportError as err:
            log.warning("the replay did not grant the %d warm-up updates (%s): collecting at once", updates, err)
            self.progress.warmup_owed = 0
            return False
        self.progress.warmup_granted(grant, updates)
        return True

    def _resume_warmup(self, cut_short_by: str) -> None:
        """A warm-up that a stop or a replay restart cut short: the rest of it, asked for again
        (a fresh replay holds no grant, and a resumed learner's replay may hold none)."""
        owed = self.progress.warmup_owed
        if owed > 0 and self._grant_warmup(owed):
            log.info("warm-up goes on after %s: %d updates left, actors paused meanwhile", cut_short_by, owed)

    # --- the run -------------------------------------------------------------------------

    def run(self) -> int:
        cfg = self.cfg
        rivals = Rivals(self.session, self.keys, "learner")
        try:
            state, branch = startup.initial_state(cfg)
            stats = startup.wait_for_replay(self.session, cfg, self.stop)
            if stats is None:
                return EXIT_OK
            # Before anything that touches the replay or the run directory: one learner a run.
            if others := rivals.wait(stop=self.stop):
                raise RefusalError(rivals.refusal(cfg.run, others))
            startup.check_replay(cfg, stats)
            self._build(stats, state)
            min_epoch = startup.agree_on_phase(cfg, stats, self.progress, self.method, self._set_phase)
        except (checkpoint.CheckpointError, RefusalError) as err:
            log.error("refusing to start: %s", err)
            return EXIT_REFUSED
        except TransportError as err:
            log.error("refusing to start: the replay did not acknowledge the run's phase: %s", err)
            return EXIT_REFUSED
        finally:
            rivals.close()

        self.run_dir.mkdir(parents=True, exist_ok=True)
        if leftovers := checkpoint.remove_leftovers(self.run_dir):
            log.info("removed %s, left by a checkpoint write cut short", ", ".join(p.name for p in leftovers))
        if branch:
            startup.record_branch(cfg, stats, self.progress, self.td3, self.obs_norm, self.goal_norm)
        self.reporter = Reporter(cfg, self.session, self.keys.metrics, fresh=state is None or branch)
        self.feeder = Feeder(
            self.session,
            self.keys.replay_sample,
            self.spec,
            cfg.batch_size,
            cfg.prefetch,
            self.progress.phase,
            min_epoch,
        )
        self.weights = LatestValue(self.session, self.keys.weights)
        self.evaluator = Evaluator(self.session, self.keys, cfg.eval_timeout_s)
        queryable = self.session.declare_queryable(self.keys.control, self.control.on_query, complete=True)
        # The token last: whoever sees the learner alive (`d2sr switch`, `d2sr status`) finds its
        # control queryable declared before it.
        token = self.session.liveliness().declare_token(self.keys.alive("learner", process_ident()))
        try:
            self._resume_warmup("the restart")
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
            self.control.refuse_pending(self.progress, "the learner is stopping")
            self.feeder.stop()
            self.evaluator.close()
            self.weights.undeclare()
            self.reporter.close()
            token.undeclare()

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
            self.progress.observe_quality(batch.quality)
            while (
                self.progress.epoch < cfg.epochs
                and self.progress.epoch_done(cfg.episodes_per_epoch)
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
        if lost := self.progress.count_batch(raw.warmup, raw.warmup_grant):
            log.warning(
                "warm-up grant %d is spent with %d of its batches not received (lost on the way, unless they "
                "come late): the warm-up makes %d updates fewer",
                raw.warmup_grant,
                lost,
                lost,
            )
        self.epoch_stats.add(metrics, warmup=raw.warmup)
        if self.progress.updates % self.cfg.weights_every == 0:
            self.publish_weights()

    # --- weights, epochs, checkpoints ----------------------------------------------------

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
        quality: dict[str, int | str] = {**p.epoch_quality()}
        if not self.spec.has_object:  # nothing to move: left out, not counted as 0
            quality.update(moved_episodes="", epoch_moved="")
        self._samples_at_epoch_end = p.quality.count(self.samples.kind, DENSE)
        self._fire_triggers()
        trigger = p.take_fired()  # what fired at this epoch's end, or since the last one
        self.reporter.epoch(
            {
                "epoch": p.epoch,
                "env_steps": p.env_steps,
                "episodes": p.episodes,
                "updates": p.updates,
                "test_success": outcome.success_rate,
                "test_final_distance": outcome.final_distance,
                **summary,
                "phase": phase_name(phase),
                "switched": int(switched),
                "resets": resets,
                "trigger": trigger,
                "wall_time_s": self.wall_time_s(),
                "test_s": test_s,
                "weights_version": p.weights_version,
                **quality,
                "warmup_updates": p.warmup_updates,
            },
            phase,
        )
        self.save_checkpoint()
        self.epoch_stats = EpochStats(self.feeder.wait_s, p.episodes)  # the eval's wait is not the feeder's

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

    def do_switch(self, why: str = "an operator's d2sr switch") -> SwitchResult:
        """The switch and reset, whoever asks (a trigger says `why`); recorded for the `trigger`
        column of the epoch it ends or falls in."""
        result = switch_to_sparse(
            self.method, self.progress, self.td3, self.feeder, self._set_phase, self.publish_weights, self._warm_up
        )
        if result.ok:
            self.progress.record(f"switch: {why}")
            self.save_checkpoint()  # a crash right after must not reset a second time
        return result

    def _indicator(self) -> list[float]:
        """The plateau indicator of every epoch of the current segment."""
        p = self.progress
        history = p.success_history if self.plateau.indicator == "success" else p.distance_history
        return history[p.segment_start :]

    def _switch_due(self) -> str | None:
        """Why the run should switch now (the trigger's reason), or None."""
        p, cfg = self.progress, self.cfg
        if not self.method.switches or p.switched:
            return None
        return switch_reason(
            cfg.switch_trigger,
            p.epoch,
            self._indicator(),
            self.plateau,
            min_epoch=cfg.min_switch_epoch,
            switch_epoch=cfg.switch_epoch,
            samples=self.samples,
            stored=self._samples_at_epoch_end,
        )

    def _fire_triggers(self) -> None:
        """At an epoch's end: switch, or reset again, if a trigger says so (recorded for the
        epoch's row). A switch the replay does not acknowledge is retried by `_maybe_auto_switch`,
        and goes in the row of the epoch it then falls in."""
        p = self.progress
        reason = self._switch_due()
        if reason is not None:
            self._last_auto_switch_try = time.monotonic()
            log.info("switching to the sparse reward: %s", reason)
            self.do_switch(reason)
            return
        if not (p.switched and self.method.reset):
            return
        reason = reset_reason(self._indicator(), self.reset_plateau, resets=p.resets, max_resets=self.cfg.resets)
        if reason is None:
            return
        self.td3.reset()  # the same reset as the switch's: buffer, normalisers and rewards stay
        p.resets += 1
        p.segment_start = p.epoch
        warmed = self._warm_up()
        self.publish_weights()
        p.record(f"reset {p.resets}: {reason}")
        self.save_checkpoint()  # a crash right after must not reset once more
        log.info("reset %d: %s%s", p.resets, reason, warmed)

    def _maybe_auto_switch(self) -> None:
        """A switch due before any epoch ends here (a branch starting at its switch epoch), or
        one the replay did not acknowledge at the epoch's end, retried."""
        reason = self._switch_due()
        if reason is None or time.monotonic() - self._last_auto_switch_try < AUTO_SWITCH_RETRY_S:
            return
        self._last_auto_switch_try = time.monotonic()
        log.info("switching to the sparse reward: %s", reason)
        result = self.do_switch(reason)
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
        self._resume_warmup("the replay's restart")

    # --- control -------------------------------------------------------------------------

    def _serve_control(self, allow_switch: bool) -> None:
        self.control.serve(self.progress, self.do_switch, self._status_line, allow_switch=allow_switch)

    def _status_line(self) -> str:
        p = self.progress
        warmup = [f"{p.warmup_owed} updates owed"] if p.warmup_owed else []
        warmup += [f"{p.warmup_lost} batches lost on the way"] if p.warmup_lost else []
        return (
            f"epoch {p.epoch}/{self.cfg.epochs}, {p.updates} updates, {p.env_steps} env steps, phase "
            f"{phase_name(p.phase)}, switched={p.switched}, weights v{p.weights_version}, "
            f"{self.feeder.queued} batches queued; rejected: {self.control.rejected} control requests, "
            f"{self.feeder.counts['bad_batch']} sample batches, {self.evaluator.rejected} eval results"
            + (f"; warm-up: {', '.join(warmup)}" if warmup else "")
        )
