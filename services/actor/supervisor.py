"""Starts N worker processes, restarts the ones that die with exponential back-off, and stops
them all on request.

Zenoh runs its own threads and a process must never fork after opening a session, so the
supervisor opens none, and workers come from a multiprocessing forkserver: a fresh process that
imports the heavy modules (torch, MuJoCo, the Fetch envs) once, then forks each worker before any
Zenoh import. Each worker opens its own session. A restarted worker is then collecting in about
a second instead of the several seconds a spawned interpreter needs to import everything again.
The supervisor itself imports none of them: it only starts, watches and stops processes.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from multiprocessing.context import ForkServerProcess

from d2sr.actor import EXIT_NO_SESSION
from d2sr.core.config import ActorConfig

log = logging.getLogger("d2sr.actor.supervisor")

PRELOAD = ["numpy", "torch", "mujoco", "gymnasium", "d2sr.core.envs", "gymnasium_robotics", "d2sr.core.networks"]
"""Imported once by the forkserver; never zenoh (nor anything that imports it). d2sr.core.envs
comes before gymnasium_robotics: it drops the Adroit notice that import would print in the log."""

FIRST_BACKOFF_S = 0.5
STABLE_S = 30.0
"""A worker that ran this long before dying is restarted after the first back-off again."""


def run_worker(cfg: ActorConfig, slot: int, restarts: int, supervisor_pid: int) -> None:
    """A worker's entry point, run in the forked worker: the import happens there, so the
    supervisor never loads torch, MuJoCo and Zenoh (some 4 s of CPU at every actor start)."""
    from d2sr.actor.worker import run_worker as worker_main

    worker_main(cfg, slot, restarts, supervisor_pid)


@dataclass
class Slot:
    """One worker slot: its current process and its restart history."""

    index: int
    actor_id: str
    process: ForkServerProcess | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = FIRST_BACKOFF_S
    restart_at: float | None = None
    exit_codes: list[int | None] = field(default_factory=list)


def next_backoff(current_s: float, ran_s: float, max_s: float) -> tuple[float, float]:
    """(wait before this restart, back-off of the following one). A worker that ran stably
    starts over from the first back-off; otherwise the back-off doubles up to `max_s`."""
    wait = FIRST_BACKOFF_S if ran_s >= STABLE_S else current_s
    wait = min(wait, max_s)
    return wait, min(wait * 2.0, max_s)


class Supervisor:
    def __init__(self, cfg: ActorConfig) -> None:
        self.cfg = cfg
        self._ctx = mp.get_context("forkserver")
        self._ctx.set_forkserver_preload(PRELOAD)
        self.slots = [Slot(i, cfg.actor_id(i)) for i in range(cfg.n)]
        self.fatal: str | None = None
        """Why the actor cannot run at all (set by poll); the caller stops and exits 1."""

    def _spawn(self, slot: Slot) -> None:
        process = self._ctx.Process(
            target=run_worker,
            args=(self.cfg, slot.index, slot.restarts, os.getpid()),
            name=f"d2sr-actor-{slot.actor_id}",
        )
        # Daemonic: multiprocessing terminates it should the supervisor exit without stop().
        process.daemon = True
        process.start()
        slot.process, slot.started_at, slot.restart_at = process, time.monotonic(), None
        log.info("worker %s started: pid %d, restarts %d", slot.actor_id, process.pid, slot.restarts)

    def start(self) -> None:
        for slot in self.slots:
            self._spawn(slot)

    def pids(self) -> list[int]:
        return [s.process.pid for s in self.slots if s.process is not None and s.process.pid is not None]

    def poll(self) -> None:
        """Notice dead workers and restart those whose back-off has passed."""
        now = time.monotonic()
        for slot in self.slots:
            process = slot.process
            if process is not None and not process.is_alive():
                ran = now - slot.started_at
                wait, slot.backoff_s = next_backoff(slot.backoff_s, ran, self.cfg.max_restart_backoff_s)
                slot.exit_codes.append(process.exitcode)
                slot.restarts += 1
                slot.restart_at = now + wait
                slot.process = None
                process.close()
                if slot.exit_codes[-1] == EXIT_NO_SESSION and self.cfg.listen:
                    # Binding a --listen endpoint fails the same way on every restart: a
                    # configuration error (the port is taken), not a crash to retry.
                    self.fatal = (
                        f"worker {slot.actor_id} could not open its Zenoh session listening on "
                        f"{', '.join(self.cfg.listen)} (see its error above)"
                    )
                    return
                log.warning(
                    "worker %s died (exit code %s after %.1f s); restart %d in %.1f s",
                    slot.actor_id,
                    slot.exit_codes[-1],
                    ran,
                    slot.restarts,
                    wait,
                )
            elif process is None and slot.restart_at is not None and now >= slot.restart_at:
                self._spawn(slot)

    def stop(self, timeout_s: float = 4.0) -> None:
        """SIGTERM every worker, wait up to `timeout_s` in all, then SIGKILL what is left."""
        running = [s.process for s in self.slots if s.process is not None]
        for process in running:
            if process.is_alive():
                process.terminate()
        deadline = time.monotonic() + timeout_s
        for process in running:
            process.join(max(0.0, deadline - time.monotonic()))
        for process in running:
            if process.is_alive():
                log.warning("worker pid %d ignored SIGTERM; killing it", process.pid)
                process.kill()
                process.join(2.0)
        for slot in self.slots:
            slot.process, slot.restart_at = None, None
        log.info("all %d workers stopped", len(self.slots))
