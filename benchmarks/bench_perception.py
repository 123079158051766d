"""Cost of ``flightd.perception.scan_to_observation`` (revolution → observation) on batches,
stage by stage, against the per-scan reference implementation ("reference") measured in
the same run.

Why: the daemon runs this once per revolution (10 Hz, one row), but ``forestsim`` runs
the very same code on every simulated revolution of a batch of worlds: 10–64 rows per
call, up to thousands of calls per second. The simulator's budget is ≈ 10 µs per row at
64 rows, with a low fixed cost per call. The peer "reference" is the plain
per-scan code, frozen in ``tests/perception_reference.py`` (one
copy, shared with the tests); the two must agree bit for bit (checked here on the
benchmark inputs as well, and by the hypothesis tests in ``tests/test_perception.py``).

Inputs: by default synthetic revolutions like the simulator's at the RPLIDAR's angular
step (360 samples, angles in [0, 360) with a random phase and ±0.15° jitter, about 30 %
zero distances: open-sky sectors plus 2 % random dropouts); ``--forestsim`` uses real
revolutions from ``forestsim.sim.world.BatchWorld`` with the realistic sensor instead.

Stages: ``frames`` (``lidar_cw_to_body_ccw_deg``), ``bin_min``, ``fill_invalid``,
``normalise``, and ``total`` (the whole ``scan_to_observation``, which also does the
validity mask and range clipping). Timing: best of ``--repeat`` rounds of a loop of
≈ ``--round-ms`` each, new and reference interleaved, so a noisy neighbour hurts both alike.

``steps 1-4`` times the simulator's compiled twin of the frames, binning and filling
(``forestsim.sim.bin_fill``) against the numpy version the daemon runs.

``--close-gaps M`` also times step 5, the gap closing (``close_gaps``, off in the reference
and by default), on the filled ranges of the same input, against the peer "rest": the whole
``scan_to_observation`` without it, measured in the same rounds; then the simulator's compiled
twin (``forestsim.sim.close_gaps``) against that numpy version.

``--odometry`` also times the daemon's other per-revolution step, the LiDAR velocity
(``flightd.odometry``: the revolution's points and their registration onto the previous
revolution), on consecutive revolutions of a forestsim world flying forward at 1 m/s
(realistic sensor), against the peer "perception": ``scan_to_observation`` of one of them.

Run: ``python benchmarks/bench_perception.py [--rows 1 16 64] [--repeat 5] [--forestsim]
[--close-gaps 0.6] [--odometry]``.
Takes a few seconds. The machine is shared: the figures are a best case, the ratio is
the robust number.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from flightd.frames import lidar_cw_to_body_ccw_deg
from flightd.perception import (
    PerceptionConfig,
    bin_min,
    close_gaps,
    fill_invalid,
    in_sectors,
    normalise,
    scan_to_observation,
)

# ----------------------------------------------------- the per-scan reference
# the frozen copy the bit-identity tests use (tests/perception_reference.py), not a second one
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import perception_reference as ref

# ------------------------------------------------------------------------------ inputs


def synthetic_revolutions(rows: int, samples: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(angle_cw_deg, distance_m), each ``(rows, samples)``: what the simulator hands over."""
    rng = np.random.default_rng(seed)
    res = 360.0 / samples
    j = np.arange(samples)
    angle = rng.uniform(0.0, res, (rows, 1)) + j * res + rng.uniform(-0.15, 0.15, (rows, samples))
    angle = np.mod(angle, 360.0)
    # trunks at a smoothly varying range, open sky (no return) in a few random sectors
    dist = rng.uniform(1.0, 15.0, (rows, 1)) + 3.0 * np.sin(np.deg2rad(angle) * rng.integers(
        2, 9, (rows, 1))) + rng.normal(0.0, 0.02, (rows, samples))
    for _ in range(4):
        centre = rng.uniform(0.0, 360.0, (rows, 1))
        half = rng.uniform(5.0, 22.0, (rows, 1))
        dist[np.abs(np.mod(angle - centre + 180.0, 360.0) - 180.0) < half] = 0.0
    dist[rng.random((rows, samples)) < 0.02] = 0.0
    return angle, np.maximum(dist, 0.0)


def forestsim_revolutions(rows: int) -> tuple[np.ndarray, np.ndarray]:
    """The revolutions of ``rows`` freshly reset forestsim worlds (realistic sensor)."""
    import dataclasses

    from forestsim.sim.config import WorldConfig, realistic_sensor
    from forestsim.sim.world import BatchWorld

    world = BatchWorld(dataclasses.replace(WorldConfig(), sensor=realistic_sensor()), rows)
    world.reset_envs(np.arange(rows), list(range(rows)))
    rev = world.last_rev
    assert rev is not None
    return rev.angle_cw_deg, rev.distance_m


# ------------------------------------------------------------------------------ timing


def best_us(fns: list[Callable[[], object]], repeat: int, round_ms: float) -> list[float]:
    """Best-of-``repeat`` µs per call of each function, rounds interleaved."""
    loops = []
    for fn in fns:
        fn()
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < round_ms / 5e3:
            fn()
            k += 1
        loops.append(max(1, int(k * 5)))
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(loops[i]):
                fn()
            best[i] = min(best[i], (time.perf_counter() - t0) / loops[i] * 1e6)
    return best


def minor_faults_per_call(fn: Callable[[], object], calls: int = 50) -> float:
    """Page faults per call: large temporaries that malloc hands back to the kernel and
    maps again cost ≈ 1–2 µs per 4 KiB page on a VM, which can outweigh the arithmetic."""
    fn()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(calls):
        fn()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / calls


def stages(angle: np.ndarray, dist: np.ndarray, cfg: PerceptionConfig):
    """(name, new, reference) callables per stage, on the intermediate arrays of this input."""
    body = ref.lidar_cw_to_body_ccw_deg(angle, cfg.mount_yaw_deg, cfg.upside_down)
    valid = np.isfinite(dist) & (dist > 0.0)
    if cfg.blanked_sectors_deg:
        valid &= ~ref.in_sectors(body, cfg.blanked_sectors_deg)
    clipped = np.clip(np.where(valid, dist, 0.0), cfg.range_min_m, cfg.range_max_m)
    binned = ref.bin_min(body, clipped, valid, cfg.n_beams)
    always = (in_sectors(np.arange(cfg.n_beams) * cfg.beam_width_deg, cfg.blanked_sectors_deg)
              if cfg.blanked_sectors_deg else None)
    ranges = ref.fill_invalid(binned, cfg.range_max_m, cfg.max_fill_gap_beams, always)
    m, u, g, r = cfg.mount_yaw_deg, cfg.upside_down, cfg.max_fill_gap_beams, cfg.range_max_m
    n = cfg.n_beams
    return [
        ("frames", lambda: lidar_cw_to_body_ccw_deg(angle, m, u),
         lambda: ref.lidar_cw_to_body_ccw_deg(angle, m, u)),
        ("bin_min", lambda: bin_min(body, clipped, valid, n),
         lambda: ref.bin_min(body, clipped, valid, n)),
        ("fill_invalid", lambda: fill_invalid(binned, r, g, always),
         lambda: ref.fill_invalid(binned, r, g, always)),
        ("normalise", lambda: normalise(ranges, r), lambda: ref.normalise(ranges, r)),
        ("total", lambda: scan_to_observation(angle, dist, cfg),
         lambda: ref.scan_to_observation(angle, dist, cfg)),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[1, 16, 64])
    ap.add_argument("--samples", type=int, default=360, help="samples per revolution")
    ap.add_argument("--beams", type=int, default=360)
    ap.add_argument("--repeat", type=int, default=5, help="rounds (best is kept)")
    ap.add_argument("--round-ms", type=float, default=20.0, help="length of one timing round")
    ap.add_argument("--forestsim", action="store_true",
                    help="real forestsim revolutions instead of synthetic ones")
    ap.add_argument("--close-gaps", type=float, default=0.0, metavar="M",
                    help="also time the gap closing of gaps under M metres (0: not timed)")
    ap.add_argument("--odometry", action="store_true",
                    help="also time the LiDAR velocity's registration of two revolutions")
    args = ap.parse_args()
    cfg = PerceptionConfig(n_beams=args.beams)
    src = "forestsim (realistic sensor)" if args.forestsim else "synthetic"
    print(f"scan_to_observation, {args.beams} beams, {src} revolutions; best of "
          f"{args.repeat} rounds; numpy {np.__version__}")
    print(f"{'rows':>4}  {'stage':<13}{'new µs/call':>12}{'µs/row':>9}"
          f"{'ref µs/call':>12}{'µs/row':>9}{'ref/new':>8}")
    for rows in args.rows:
        if args.forestsim:
            angle, dist = forestsim_revolutions(rows)
        else:  # the first rows of one batch: the smaller batches are typical too
            angle, dist = synthetic_revolutions(max(rows, 64), args.samples, seed=0)
            angle, dist = angle[:rows], dist[:rows]
        new, old = scan_to_observation(angle, dist, cfg), ref.scan_to_observation(angle, dist, cfg)
        if new.dtype != old.dtype or not np.array_equal(new.view(np.int32), old.view(np.int32)):
            print(f"  {rows} rows: new and reference observations DIFFER", file=sys.stderr)
            return 1
        zeros = float(np.mean(dist == 0.0))
        for name, f_new, f_old in stages(angle, dist, cfg):
            t_new, t_old = best_us([f_new, f_old], args.repeat, args.round_ms)
            print(f"{rows:>4}  {name:<13}{t_new:12.1f}{t_new / rows:9.2f}"
                  f"{t_old:12.1f}{t_old / rows:9.2f}{t_old / t_new:7.1f}x")
        faults = [minor_faults_per_call(lambda f=f, a=angle, d=dist: f(a, d, cfg))
                  for f in (scan_to_observation, ref.scan_to_observation)]
        print(f"      ({zeros:.0%} zero distances; observations identical to the reference; "
              f"minor page faults per call: new {faults[0]:.0f}, reference {faults[1]:.0f})")
        from flightd.perception import _bin_fill_rows
        from forestsim.sim.bin_fill import bin_fill_rows  # the simulator's compiled twin

        bin_fill_rows(angle, dist, cfg)  # compiled (or loaded from numba's cache) first
        t_jit, t_np = best_us([lambda a=angle, d=dist: bin_fill_rows(a, d, cfg),
                               lambda a=angle, d=dist: _bin_fill_rows(a, d, cfg)],
                              args.repeat, args.round_ms)
        print(f"{rows:>4}  {'steps 1-4':<13}{t_jit:12.1f}{t_jit / rows:9.2f}"
              f"{'numpy':>12}{t_np / rows:9.2f}{t_np / t_jit:7.1f}x faster than numpy "
              "(forestsim.sim.bin_fill: frames, binning, filling; the same bits)")
        if args.close_gaps > 0:
            ranges = ref.fill_invalid(ref.bin_min(
                ref.lidar_cw_to_body_ccw_deg(angle), dist, np.isfinite(dist) & (dist > 0.0),
                cfg.n_beams), cfg.range_max_m, cfg.max_fill_gap_beams)
            k = PerceptionConfig(close_gaps_m=args.close_gaps).close_gaps_window_beams
            t_gap, t_rest = best_us([
                lambda r=ranges, k=k: close_gaps(r, args.close_gaps, k, cfg.range_max_m),
                lambda a=angle, d=dist: scan_to_observation(a, d, cfg)],
                args.repeat, args.round_ms)
            print(f"{rows:>4}  {'close_gaps':<13}{t_gap:12.1f}{t_gap / rows:9.2f}"
                  f"{'rest':>12}{t_rest / rows:9.2f}{t_gap / t_rest:7.1f}x the rest "
                  f"({args.close_gaps} m, {k} beams)")
            from forestsim.sim.close_gaps import close_rows  # the simulator's compiled twin

            def compiled(r=ranges, k=k):
                return close_rows(r.reshape(-1, r.shape[-1]).copy(), args.close_gaps, k,
                                  cfg.range_max_m)

            compiled()  # compiled (or loaded from numba's cache) before it is timed
            t_jit, t_np = best_us([compiled, lambda r=ranges, k=k: close_gaps(
                r, args.close_gaps, k, cfg.range_max_m)], args.repeat, args.round_ms)
            print(f"{rows:>4}  {'  compiled':<13}{t_jit:12.1f}{t_jit / rows:9.2f}"
                  f"{'numpy':>12}{t_np / rows:9.2f}{t_np / t_jit:7.1f}x faster than numpy "
                  "(forestsim.sim.close_gaps, the same bits)")
    if args.odometry:
        odometry(cfg, args.repeat, args.round_ms)
    return 0


def odometry(cfg: PerceptionConfig, repeat: int, round_ms: float) -> None:
    """The LiDAR velocity per revolution against perception per revolution (one row)."""
    import dataclasses

    from flightd.odometry import OdometryConfig, register, scan_points
    from forestsim.sim.config import WorldConfig, realistic_sensor
    from forestsim.sim.world import BatchWorld

    ocfg = OdometryConfig()
    world = BatchWorld(dataclasses.replace(WorldConfig(action_repeat=5),
                                           sensor=realistic_sensor()), 8)
    world.reset_envs(np.arange(8), list(range(8)))
    for _ in range(20):  # on its way at 1 m/s
        world.step(np.tile([1.0, 0.0], (8, 1)))
    revs = []
    for _ in range(2):
        world.step(np.tile([1.0, 0.0], (8, 1)))
        revs.append((world._rev_angle.copy(), world._rev_dist.copy()))
    (a0, d0), (a1, d1) = revs
    guess = (0.1, 0.0)  # 1 m/s over one revolution
    t_odo, t_perc = [], []
    for i in range(8):
        prev = scan_points(a0[i], d0[i], ocfg)

        def odo(i=i, prev=prev):
            return register(prev, scan_points(a1[i], d1[i], ocfg), guess, ocfg)

        t = best_us([odo, lambda i=i: scan_to_observation(a1[i], d1[i], cfg)], repeat, round_ms)
        t_odo.append(t[0])
        t_perc.append(t[1])
        npts = len(prev)
    print(f"\nLiDAR velocity (flightd.odometry: points + ICP onto the previous revolution), "
          f"8 forests, {npts} points in the last: median {np.median(t_odo):.0f} µs per "
          f"revolution (max {max(t_odo):.0f}); perception (scan_to_observation, one row) "
          f"{np.median(t_perc):.0f} µs: {np.median(t_odo) / np.median(t_perc):.1f}× perception")


if __name__ == "__main__":
    sys.exit(main())
