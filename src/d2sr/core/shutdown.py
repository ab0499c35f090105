"""Stopping on SIGINT / SIGTERM, the one way every d2sr process does it.

A signal only sets an Event; the program then stops in its own order (the learner checkpoints,
`d2sr train` stops its services one by one, sessions close), never from inside a handler. A
process started by `d2sr train` or `d2sr experiment` also stops when its parent dies.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Ctrl-C in a terminal, and what systemd, Slurm, `d2sr train` and the tests send."""


def stop_on_signals(stop: threading.Event, log: logging.Logger | None = None) -> Callable[[], None]:
    """Set `stop` on SIGINT or SIGTERM (logging the signal on `log`, if given); returns a
    function that puts the previous handlers back.

    Off the main thread nothing is installed (Python allows handlers only there): a `main()`
    run in a thread by a test or another program is stopped by its caller through `stop`.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, _frame: object) -> None:
        if log is not None:
            log.info("%s received, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}

    def restore() -> None:
        for s, old in previous.items():
            signal.signal(s, old)

    return restore


PARENT_ENV = "D2SR_PARENT_PID"
"""Set by `d2sr train` and `d2sr experiment` for the processes they start: the pid whose death
stops them. A service started by hand, systemd or Slurm has none and never watches."""
PARENT_POLL_S = 0.5
ORPHAN_GRACE_S = 5.0
"""After its parent died, how long a process may take to stop in its own order before it exits."""
EXIT_ORPHANED = 75
_PR_SET_PDEATHSIG = 1


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a process this one starts and must not outlive: ours, with our pid
    as its parent to watch (`stop_with_parent`)."""
    return {**os.environ, **(extra or {}), PARENT_ENV: str(os.getpid())}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # an unreaped zombie still answers kill(0)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _set_parent_death_signal() -> None:
    """Linux: the kernel sends SIGTERM when the thread that forked us dies, however it dies."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            logging.getLogger(__name__).debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
    except (OSError, AttributeError) as err:
        logging.getLogger(__name__).debug("no prctl: %s", err)


def stop_with_parent(
    stop: threading.Event, log: logging.Logger | None = None, *, parent_pid: int | None = None
) -> int | None:
    """Set `stop` when the parent dies: `parent_pid`, else $D2SR_PARENT_PID; nothing without one.

    A killed `d2sr train` (kill -9, an OOM kill, a closed terminal, a session's end) must not
    leave its services training on as orphans that a resume would then run beside. Two ways,
    so that one suffices: PR_SET_PDEATHSIG where the parent is our direct parent (Linux; it
    arrives as SIGTERM, which `stop_on_signals` turns into `stop`), and a thread polling the
    parent's pid (portable; it also covers a parent that is not our direct one, as the actor
    supervisor is for its forkserver's workers). Should the process not stop within
    ORPHAN_GRACE_S of `stop`, the thread ends it with EXIT_ORPHANED. Returns the watched pid."""
    if parent_pid is None:
        text = os.environ.get(PARENT_ENV, "")
        parent_pid = int(text) if text.isdigit() else None
    if not parent_pid:
        return None
    logger = log or logging.getLogger(__name__)
    if parent_pid == os.getppid():
        _set_parent_death_signal()
    watched: int = parent_pid

    def watch() -> None:
        while _alive(watched):
            time.sleep(PARENT_POLL_S)
        logger.warning("parent process %d is gone; stopping", watched)
        stop.set()
        time.sleep(ORPHAN_GRACE_S)
        logger.error("still running %.0f s after parent %d died; exiting", ORPHAN_GRACE_S, watched)
        logging.shutdown()
        os._exit(EXIT_ORPHANED)

    if not _alive(watched):  # it died before the watch began (or before PDEATHSIG was set)
        stop.set()
    threading.Thread(target=watch, name="d2sr-parent-watch", daemon=True).start()
    return watched
