"""The per-scan reference implementation of flightd.perception (one scan at a time) — frozen.

The fast code must agree with it bit for bit (``tests/test_perception.py``), and
``benchmarks/bench_perception.py`` times it as its peer "reference". Copied verbatim, one copy
for both. Not part of the package: do not change it.
"""

from __future__ import annotations

import numpy as np

from flightd.perception import PerceptionError


def wrap_deg(angle_deg):
    w = np.mod(angle_deg, 360.0)
    return np.where(w >= 360.0, 0.0, w) if isinstance(w, np.ndarray) else (0.0 if w >= 360.0 else w)


def lidar_cw_to_body_ccw_deg(angle_cw_deg, mount_yaw_deg=0.0, upside_down=False):
    sign = 1.0 if upside_down else -1.0
    return wrap_deg(mount_yaw_deg + sign * np.asarray(angle_cw_deg, dtype=np.float64))


def in_sectors(angle_deg, sectors):
    a = np.mod(np.asarray(angle_deg, dtype=np.float64), 360.0)
    mask = np.zeros(a.shape, dtype=bool)
    for start, end in sectors:
        s, e = float(start) % 360.0, float(end) % 360.0
        if s <= e:
            mask |= (a >= s) & (a <= e)
        else:  # wraps through 0
            mask |= (a >= s) | (a <= e)
    return mask


def bin_min(angle_ccw_deg, distance_m, valid, n_beams):
    angle = np.asarray(angle_ccw_deg, dtype=np.float64)
    dist = np.asarray(distance_m, dtype=np.float64)
    if angle.shape != dist.shape or np.shape(valid) != dist.shape:
        raise PerceptionError(
            f"angle, distance and valid arrays differ in shape: {angle.shape}, {dist.shape}, "
            f"{np.shape(valid)}"
        )
    lead = dist.shape[:-1]
    rows = int(np.prod(lead)) if lead else 1
    width = 360.0 / n_beams
    idx = np.floor(np.mod(angle + width / 2.0, 360.0) / width).astype(np.int64) % n_beams
    flat_idx = (np.arange(rows).reshape(-1, 1) * n_beams + idx.reshape(rows, -1))[
        np.asarray(valid).reshape(rows, -1)
    ]
    out = np.full(rows * n_beams, np.inf)
    np.minimum.at(out, flat_idx, dist.reshape(rows, -1)[np.asarray(valid).reshape(rows, -1)])
    return out.reshape(*lead, n_beams)


def fill_invalid(ranges, range_max_m, max_gap, always_fill=None):
    r = np.asarray(ranges, dtype=np.float64)
    n = r.shape[-1]
    lead = r.shape[:-1]
    r2 = r.reshape(-1, n)
    valid = np.isfinite(r2)
    out = r2.copy()
    if valid.all():
        return out.reshape(r.shape)
    ext_valid = np.concatenate([valid, valid], axis=1)
    pos = np.arange(2 * n)
    prev = np.maximum.accumulate(np.where(ext_valid, pos, -1), axis=1)[:, n:]  # for p = j + n
    nxt = np.minimum.accumulate(np.where(ext_valid, pos, 4 * n)[:, ::-1], axis=1)[:, ::-1][:, :n]
    any_valid = valid.any(axis=1, keepdims=True)
    prev_c = np.clip(prev, 0, 2 * n - 1) % n
    nxt_c = np.clip(nxt, 0, 2 * n - 1) % n
    rows = np.arange(r2.shape[0]).reshape(-1, 1)
    neighbour = np.minimum(r2[rows, prev_c], r2[rows, nxt_c])
    gap = (nxt + n) - prev - 1  # length of the run of empty bins containing j
    short = gap <= max_gap
    if always_fill is not None:
        short = short | np.broadcast_to(np.asarray(always_fill, dtype=bool), short.shape)
    fill = np.where(short & any_valid, neighbour, range_max_m)
    out = np.where(valid, r2, fill)
    return out.reshape(*lead, n)


def normalise(ranges_m, range_max_m):
    h = range_max_m / 2.0
    return np.clip((np.asarray(ranges_m, dtype=np.float64) - h) / h, -1.0, 1.0).astype(np.float32)


def scan_to_ranges(angle_cw_deg, distance_m, cfg):
    dist = np.asarray(distance_m, dtype=np.float64)
    angle_body = lidar_cw_to_body_ccw_deg(angle_cw_deg, cfg.mount_yaw_deg,
                                                     cfg.upside_down)
    valid = np.isfinite(dist) & (dist > 0.0)
    if cfg.blanked_sectors_deg:
        valid &= ~in_sectors(angle_body, cfg.blanked_sectors_deg)
    clipped = np.clip(np.where(valid, dist, 0.0), cfg.range_min_m, cfg.range_max_m)
    binned = bin_min(angle_body, clipped, valid, cfg.n_beams)
    always = (in_sectors(np.arange(cfg.n_beams) * cfg.beam_width_deg,
                                    cfg.blanked_sectors_deg)
              if cfg.blanked_sectors_deg else None)
    return fill_invalid(binned, cfg.range_max_m, cfg.max_fill_gap_beams, always)


def scan_to_observation(angle_cw_deg, distance_m, cfg):
    return normalise(scan_to_ranges(angle_cw_deg, distance_m, cfg),
                                cfg.range_max_m)
