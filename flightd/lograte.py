"""Rate limits for log lines that repeat at the loop's rate (a lost link, a missing device):
the first line at once, then one line every ``every_s`` with how many were left out."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Hashable

#: How often a condition that lasts is logged again (s).
REPEAT_EVERY_S = 10.0


class RepeatLimiter(logging.Filter):
    """Lets the first of a run of equal messages through, then one every ``every_s`` that
    says how many were left out since. As a :class:`logging.Filter` the message text is the
    key; :meth:`log` takes an explicit key for messages whose text varies."""

    def __init__(self, every_s: float = REPEAT_EVERY_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.every_s = every_s
        self.clock = clock
        self._runs: dict[Hashable, tuple[float, int]] = {}  # key → (last logged, left out)

    def admit(self, key: Hashable) -> tuple[bool, int]:
        """Whether to log ``key`` now, and how many of it were left out before this one."""
        now = self.clock()
        run = self._runs.get(key)
        if run is None or now - run[0] >= self.every_s:
            self._runs[key] = (now, 0)
            return True, 0 if run is None else run[1]
        self._runs[key] = (run[0], run[1] + 1)
        return False, 0

    def filter(self, record: logging.LogRecord) -> bool:
        ok, left_out = self.admit((record.name, record.levelno, record.getMessage()))
        if ok and left_out:
            record.msg = f"{record.getMessage()} (and {left_out} more like it since the last)"
            record.args = None
        return ok

    def log(self, logger: logging.Logger, level: int, key: Hashable, msg: str,
            *args: object) -> bool:
        """Log ``msg % args`` unless ``key`` was logged less than ``every_s`` ago."""
        ok, left_out = self.admit(key)
        if ok:
            logger.log(level, msg + (f" ({left_out} more since the last report)"
                                     if left_out else ""), *args)
        return ok

    def end(self, key: Hashable) -> int:
        """Forget ``key`` (the condition is over); returns how many were left out since its
        last line."""
        run = self._runs.pop(key, None)
        return 0 if run is None else run[1]
