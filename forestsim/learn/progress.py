"""The status line of a training run (``forestsim train``, ``forestsim imitate``, a sweep's
trials): decisions done of the total, decisions per second over the last
:data:`RATE_WINDOW_S`, the time left at that rate, and the last held-out evaluation with the
best so far, on stderr.

On a terminal the line is rewritten in place (``\\r``) at most every :data:`TTY_EVERY_S`;
anywhere else (a CI log, ``nohup``, the journal, a Ray worker) it is a plain line at most
every :data:`PLAIN_EVERY_S`, so a log of a twenty-minute run holds about forty of them.
It is written here rather than with tqdm or rich because both keep ``\\r`` in a file and
neither measures its rate over a fixed window.
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from collections.abc import Callable
from typing import TextIO

TTY_EVERY_S = 1.0  # a terminal's line is rewritten at most this often
PLAIN_EVERY_S = 30.0  # a log gets one line at most this often
RATE_WINDOW_S = 10.0  # decisions per second are measured over about this long
_SAMPLE_S = 0.5  # the rate's samples are this far apart (an update per step stays cheap)


def format_duration(seconds: float) -> str:
    """``1h02m``, ``4m05s`` or ``17s``."""
    s = round(seconds)
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class Progress:
    """One run's status line. ``update(done)`` at every step (cheap), ``evaluated(...)``
    after each held-out evaluation, ``message(text)`` for lines of their own (the status
    line steps aside on a terminal), ``close()`` at the end (the final line)."""

    def __init__(self, total: int, done: int = 0, *, label: str = "", enabled: bool = True,
                 stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        self.total = int(total)
        self.done = int(done)
        self.label = label
        self.enabled = enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = _isatty(self.stream)
        self.every = TTY_EVERY_S if self.tty else PLAIN_EVERY_S
        self.clock = clock
        self.stage = ""
        self.last_eval: tuple[int, float] | None = None  # (decisions, success rate)
        self.best: tuple[int, float] | None = None
        # from the first update on: setting up a run is not its rate
        self._samples: deque[tuple[float, int]] = deque()
        self._drawn_at: float | None = None
        self._text = ""  # the last line drawn
        self._shown = False  # a terminal line is on screen, unterminated

    def update(self, done: int) -> None:
        self.done = int(done)
        now = self.clock()
        if not self._samples or now - self._samples[-1][0] >= _SAMPLE_S:
            self._samples.append((now, self.done))
            while len(self._samples) > 2 and now - self._samples[1][0] >= RATE_WINDOW_S:
                self._samples.popleft()
        if self._drawn_at is None or now - self._drawn_at >= self.every:
            self._draw(now)

    def evaluated(self, done: int, success_rate: float) -> None:
        """A held-out evaluation at ``done`` decisions (which ends the stage); the best is
        the latest of the highest (as ``best.zip`` is kept)."""
        self.stage = ""
        self.last_eval = (int(done), float(success_rate))
        if self.best is None or success_rate >= self.best[1]:
            self.best = self.last_eval

    def set_stage(self, stage: str) -> None:
        """What the run is doing besides flying (``evaluating``); a terminal shows it at once."""
        self.stage = stage
        if self.tty:
            self._draw(self.clock())

    def rate(self) -> float | None:
        """Decisions per second over the last :data:`RATE_WINDOW_S` (None before any)."""
        if not self._samples:
            return None
        (t0, n0), (t1, n1) = self._samples[0], (self.clock(), self.done)
        return (n1 - n0) / (t1 - t0) if t1 > t0 and n1 > n0 else None

    def line(self) -> str:
        pct = 100.0 * self.done / self.total if self.total else 100.0
        parts = [f"{self.done:,}/{self.total:,} decisions ({pct:.1f} %)"]
        rate = self.rate()
        left = max(0, self.total - self.done)
        parts.append(f"{rate:,.0f}/s" if rate else "-/s")
        parts.append(f"ETA {format_duration(left / rate)}" if rate else "ETA -")
        if self.last_eval is not None and self.best is not None:
            (n, s), (bn, bs) = self.last_eval, self.best
            parts.append(f"eval {100 * s:.1f} % at {n:,} (best {100 * bs:.1f} % at {bn:,})")
        if self.stage:
            parts.append(self.stage)
        return (f"{self.label}: " if self.label else "") + " | ".join(parts)

    def message(self, text: str, file: TextIO | None = None) -> None:
        """``text`` on a line of its own (stdout by default), the status line redrawn below."""
        self._clear()
        print(text, file=sys.stdout if file is None else file, flush=True)
        if self._drawn_at is not None and self.tty:
            self._draw(self.clock())

    def close(self) -> None:
        """The final line (a terminal's line is ended)."""
        if self.enabled:
            self.stage = ""
            if self.line() != self._text or (self.tty and not self._shown):
                self._draw(self.clock())
            if self.tty:
                self.stream.write("\n")
                self.stream.flush()
            self._shown = False

    def _draw(self, now: float) -> None:
        self._drawn_at = now
        if not self.enabled:
            return
        text = self._text = self.line()
        if self.tty:
            width = _columns(self.stream)
            self.stream.write("\r" + (text[:width - 1] if width > 1 else text) + "\x1b[K")
            self._shown = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def _clear(self) -> None:
        if self._shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._shown = False


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def _columns(stream: TextIO) -> int:
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, ValueError, OSError):
        return 80
