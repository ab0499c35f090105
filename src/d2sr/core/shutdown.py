"""Stopping on SIGINT / SIGTERM, the one way every d2sr process does it.

A signal only sets an Event; the program then stops in its own order (the learner checkpoints,
`d2sr train` stops its services one by one, sessions close), never from inside a handler.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable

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
