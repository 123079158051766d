"""When to look at the serial port again: :class:`RevolutionPacer`.

Waking up to read costs more CPU than decoding, so a transport sleeps until the next
revolution should be complete (the last one's end plus the measured period plus the packet
that closes it) and decodes all that arrived in one call; a late one is polled every
``poll_s``.
"""

from __future__ import annotations

from collections.abc import Iterable

from . import protocol as P
from .scan import Scan

#: While streaming, poll this often when a revolution is late.
POLL_S = 0.01


class RevolutionPacer:
    def __init__(self, poll_s: float = POLL_S) -> None:
        self.poll_s = poll_s
        self._end: float | None = None  # host time of the last delivered revolution's end
        self.period_s: float | None = None  # smoothed revolution period
        self._missed = False

    def delivered(self, scans: Iterable[Scan]) -> None:
        for sc in scans:
            if self._end is not None:
                dt = sc.timestamp - self._end
                if 0.02 < dt < 1.0:  # ignore restarts and partial revolutions
                    self.period_s = dt if self.period_s is None \
                        else 0.8 * self.period_s + 0.2 * dt
            self._end = sc.timestamp
        self._missed = False

    def next_wait(self, mode: P.ScanMode | None, now: float) -> float:
        """Seconds to sleep before the next read-and-decode, at host time ``now``."""
        if self._end is None or self.period_s is None or mode is None or self._missed:
            return self.poll_s
        self._missed = True  # if this wake-up finds no revolution, poll after it
        spp = P.SAMPLES_PER_PACKET.get(mode.answer_type, 1)
        packet_s = spp * mode.us_per_sample * 1e-6
        due = self._end + self.period_s + 1.5 * packet_s + 0.002 - now
        return min(max(due, self.poll_s), 2.0 * self.period_s)
