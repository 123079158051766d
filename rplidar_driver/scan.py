"""One revolution of the lidar (:class:`Scan`) and the assembler that cuts the sample
stream into revolutions.

Angle convention — read this before using the numbers:
    ``Scan.angle_deg`` is the **sensor's own** convention, unchanged from the wire:
    degrees **clockwise** seen from above, 0° pointing away from the A2's cable lead
    (the cable exits at 180°), values in [0, 360). Keeping the raw convention lets a
    capture be compared byte-for-byte with Slamtec's tools. ``Scan.ccw_angles_deg()`` gives
    the counter-clockwise equivalent ``(-angle) mod 360`` for an upright sensor whose 0°
    mark is the body's forward axis; mounting yaw and upside-down mounting are applied in
    ``flightd.frames`` (this package deliberately does not import flightd).

Invalid samples (no return) are kept, with ``distance_m == 0.0``, so a consumer can tell
"nothing within range" from "no sample at this angle".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .decode import DecoderStats, NodeBatch


@dataclass
class Scan:
    """One 360° revolution.

    ``angle_deg``: float64, clockwise from the sensor's front, [0, 360).
    ``distance_m``: float64 metres, 0.0 = invalid sample (no return).
    ``quality``: int array, 0..255 (SDK scale).
    ``t_sample``: float64 estimated host time (``time.time()`` seconds) of each sample,
    back-dated from the arrival time of the bytes by the mode's sample period.
    ``timestamp``: host time at which the revolution completed (its last sample).
    ``mode``: the scan mode's name ("Standard", "Express", "Boost", "Sensitivity", ...).
    """

    angle_deg: np.ndarray
    distance_m: np.ndarray
    quality: np.ndarray
    t_sample: np.ndarray
    timestamp: float
    mode: str

    def __len__(self) -> int:
        return int(self.angle_deg.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of samples that carry a range."""
        return self.distance_m > 0.0

    def ccw_angles_deg(self) -> np.ndarray:
        """Counter-clockwise angles ``(-angle_deg) mod 360`` (upright sensor, no mount yaw)."""
        return np.mod(-self.angle_deg, 360.0)

    def to_json_dict(self) -> dict:
        """The CLI's JSON line: ``{"t", "angle_deg", "distance_m", "quality"}``."""
        return {"t": self.timestamp,
                "angle_deg": np.round(self.angle_deg, 4).tolist(),
                "distance_m": np.round(self.distance_m, 5).tolist(),
                "quality": self.quality.astype(int).tolist()}


_Q14_90 = 16384


class RevolutionAssembler:
    """Cuts decoded samples into revolutions at each start flag where the angle wraps.

    The samples before the first start flag (a partial revolution after the scan began or
    after a restart; a start flag on the very first sample does not count, since the
    device sets it wherever the rotor happens to be) are dropped and counted in
    ``stats.dropped_revolutions``. A
    "revolution" that grows beyond ``max_samples`` without a start flag (a start sample
    lost to corruption in a format without checksums) is emitted early so memory stays
    bounded and the consumer keeps receiving data. ``wrap_deg``: a backwards angle jump
    that counts as a wrap without a start flag — 180° for checksummed formats, where angles
    can be trusted, 340° for standard nodes, where a garbage node may carry any angle.
    """

    def __init__(self, mode: str, stats: DecoderStats, max_samples: int = 20000,
                 wrap_deg: float = 180.0) -> None:
        self.mode = mode
        self._wrap_q14 = int(wrap_deg * 16384 / 90)
        self.stats = stats
        self.max_samples = max_samples
        self._parts: list[tuple[NodeBatch, np.ndarray]] = []
        self._count = 0
        self._started = False
        self._seen = 0  # samples seen since the (re)start
        self._last_angle: int | None = None

    def reset(self) -> None:
        """Forget the partial revolution (the scan was restarted)."""
        if self._parts:
            self.stats.dropped_revolutions += 1
        self._parts = []
        self._count = 0
        self._started = False
        self._seen = 0
        self._last_angle = None

    def push(self, batch: NodeBatch, t_sample: np.ndarray) -> list[Scan]:
        out: list[Scan] = []
        if len(batch) == 0:
            return out
        a = batch.angle_q14
        prev = np.empty_like(a)
        prev[1:] = a[:-1]
        prev[0] = self._last_angle if self._last_angle is not None else -1
        drop = prev - a
        # a revolution starts where the device says so *and* the angle really wrapped, or
        # where the angle jumped back by more than ``wrap_deg`` though the flagged sample
        # was lost (a dropped capsule); a stray start flag from a misaligned standard node
        # (no checksum) then cannot split a scan
        cut = (batch.start & ((drop > _Q14_90) | (prev < 0))) | (drop > self._wrap_q14)
        self._last_angle = int(a[-1])
        cuts = np.flatnonzero(cut).tolist()
        if cuts and cuts[0] == 0 and self._seen == 0:
            # the device flags the very first sample after a start: that revolution is
            # partial (it begins wherever the rotor happened to be), so it is not a cut
            cuts = cuts[1:]
        self._seen += len(batch)
        prev = 0
        for c in cuts:
            if c > prev:
                self._append(batch, t_sample, prev, c, out)
            if self._started and self._count:
                out.append(self._emit())
            elif self._parts:
                self.stats.dropped_revolutions += 1
                self._parts, self._count = [], 0
            self._started = True
            prev = c
        self._append(batch, t_sample, prev, len(batch), out)
        return out

    def _append(self, batch: NodeBatch, t: np.ndarray, a: int, b: int, out: list[Scan]) -> None:
        if b <= a:
            return
        part = NodeBatch(batch.angle_q14[a:b], batch.dist_q2[a:b], batch.quality[a:b],
                         batch.start[a:b])
        self._parts.append((part, t[a:b]))
        self._count += b - a
        if self._count >= self.max_samples:
            if self._started:
                out.append(self._emit())
            else:
                self.stats.dropped_revolutions += 1
                self._parts, self._count = [], 0

    def _emit(self) -> Scan:
        batch = NodeBatch.concat([p for p, _ in self._parts])
        t = np.concatenate([t for _, t in self._parts]) if len(self._parts) > 1 \
            else self._parts[0][1]
        self._parts, self._count = [], 0
        self.stats.revolutions += 1
        return Scan(angle_deg=batch.angle_q14 * (90.0 / 16384.0),
                    distance_m=batch.dist_q2 * (0.25 / 1000.0),
                    quality=batch.quality.astype(np.int64, copy=False),
                    t_sample=np.asarray(t, dtype=np.float64),
                    timestamp=float(t[-1]), mode=self.mode)
