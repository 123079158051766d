"""When to look at the serial port again: :class:`RevolutionPacer`.

Why: on a host that does nothing else, the cost of a LiDAR stream is the number of times
the process wakes up to read and decode, not the decoding itself (a 25 ms wake-up costs
about as much CPU as decoding a whole revolution in one call). The consumer only needs a
*revolution*, and revolutions arrive at a steady 5–15 Hz, so both transports sleep until
the next one should be complete — the end of the last one plus the measured period plus
the packet that closes it — and decode everything that accumulated at once. If it is not
complete yet (the motor slowed, the OS buffered), they poll every ``poll_s``.
"""

from __future__ import annotations

from collections.abc import Iterable

from . import protocol as P
from .scan import Scan


class RevolutionPacer:
    def __init__(self, poll_s: float = 0.01) -> None:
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
