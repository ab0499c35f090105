"""Python's logging: its set-up, a rate-limited logger for floods of bad input, and `one_line`
for an error quoted in a message. The replay's episode logs are `d2sr.core.episode_log`'s."""

from __future__ import annotations

import logging
import time
from collections import Counter


def setup_logging(level: str = "info", name: str = "") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format=f"%(asctime)s %(levelname)s {name + ' ' if name else ''}%(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def one_line(err: BaseException, limit: int = 300) -> str:
    """`Type: message` on one line, cut to `limit` characters, for an error message that quotes
    another library's error (torch's and onnx's span several lines)."""
    text = " ".join(f"{type(err).__name__}: {err}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class RateLimitedLogger:
    """Logs the first occurrence of each reason at once, then at most one summary per
    `interval_s`, so a flood of garbage cannot flood the log."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._log = logger
        self._interval = interval_s
        self._last = -float("inf")
        self._suppressed: Counter[str] = Counter()
        self._seen: set[str] = set()

    def warning(self, reason: str, message: str, *args: object) -> None:
        now = time.monotonic()
        if reason not in self._seen or now - self._last >= self._interval:
            self._seen.add(reason)
            self._last = now
            if self._suppressed:
                summary = ", ".join(f"{k}: {v}" for k, v in sorted(self._suppressed.items()))
                self._log.warning("(suppressed since last report: %s)", summary)
                self._suppressed.clear()
            self._log.warning(message, *args)
        else:
            self._suppressed[reason] += 1
