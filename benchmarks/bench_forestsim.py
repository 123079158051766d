"""Speed of the forestsim core: env-steps/s and reset time, against the original simulator.

Unit: **env-steps/s = physics steps of 20 ms (50 Hz) summed over all worlds of the
batch**, the unit the original was measured in (one ``MyEnv.step`` = one 20 ms step).
With ``action_repeat=5`` one decision is 5 physics steps; both rates are printed.
Actions are uniform random in [-1, 1]² (like the original's measurement, which keeps
the drone near the start) and, separately, "forward" (vx = 1 with random vy, so the
drone flies into the forest, sees more trunks and ends episodes); episodes auto-reset
through :class:`forestsim.learn.vecenv.ForestVecEnv`, so resets are included in the rate.

Peer figures (the original code is not installed here): ≈ 1.8 k env-steps/s on one
core with random actions and a median ``reset()`` of 0.13 s, measured on this machine
type with the original simulator (github.com/vision-agh/python_drone_game_laser_scan).

Two figures per row: the default **one thread** (what a PPO run gets: the learner has the
other core), and **all cores** (``ForestVecEnv(threads=True)``: the compiled world loop
spread over numba's threads — 2 on this machine; perception and the rest stay on one).
The original was measured on one core, so the one-thread column is the like-for-like one.

Last, the whole evaluation loop with the shipped policy flying (its ONNX inference
included), against the original's ≈ 1 k env-steps/s with its policy in the loop.

The last rows lay a world preset (``--preset``, default ``field``: the real forest's
switches) over the realistic world, so its cost is measured in the same run, then add the
shipped policy's gap closing (``flightd.perception.close_gaps``) to it.

Run: ``python benchmarks/bench_forestsim.py [--seconds 0.7] [--repeat 3] [--sizes 1,16,64]
[--preset field] [--only-preset]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import warnings

import numpy as np

from flightd.config import SHIPPED_POLICY
from forestsim.learn.vecenv import ForestVecEnv
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.world import BatchWorld

ORIGINAL_STEPS_PER_S = 1796.0  # the original simulator, random actions, quiet, median of 3 × 20 s
ORIGINAL_RESET_S = 0.13  # the original simulator, median over seeds 0–29, quiet
ORIGINAL_WITH_POLICY = 993.0  # the original simulator, whole loop with SB3 predict, quiet


def with_policy(episodes: int) -> tuple[float, float, float]:
    """(env-steps/s, decisions, success rate) of ``forestsim evaluate``'s loop flying the
    shipped ONNX policy (6-member ensemble + shield, onnxruntime) over held-out forests."""
    from forestsim.evaluate import evaluate
    from forestsim.runs import load_policy, world_for

    policy = load_policy(SHIPPED_POLICY)
    cfg = world_for(str(SHIPPED_POLICY), [], False)
    decisions = [0]

    def act(obs: np.ndarray) -> np.ndarray:
        decisions[0] += len(obs)
        return policy(obs)

    t0 = time.perf_counter()
    res = evaluate(act, cfg, episodes=episodes, seed=2024)
    dt = time.perf_counter() - t0
    return decisions[0] * cfg.action_repeat / dt, decisions[0], res["success_rate"]


def steps_per_s(cfg: WorldConfig, n: int, seconds: float, mode: str,
                threads: bool = False, repeat: int = 3) -> tuple[float, float]:
    """(physics env-steps/s, decisions/s): the median of ``repeat`` windows of ``seconds``
    each, one batch flying on through all of them (this VM's speed wanders by ±20 % from
    second to second; the median of short windows is steadier than one long one)."""
    venv = ForestVecEnv(n, config=cfg, seed=0, threads=threads)
    venv.reset()
    rng = np.random.default_rng(0)
    pool = rng.uniform(-1.0, 1.0, (64, n, 2)).astype(np.float32)
    if mode == "forward":
        pool[..., 0] = 1.0
    for k in range(5):  # warm-up
        venv.step(pool[k])
    calls = 0
    rates = []
    for _ in range(repeat):
        c0, t0 = calls, time.perf_counter()
        while True:
            venv.step(pool[calls % 64])
            calls += 1
            if calls % 10 == 0 and time.perf_counter() - t0 >= seconds:
                break
        rates.append((calls - c0) * n / (time.perf_counter() - t0))
    decisions = statistics.median(rates)
    return decisions * cfg.action_repeat, decisions


def reset_times_ms(cfg: WorldConfig, seeds: int = 30) -> list[float]:
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 0)
    out = []
    for s in range(seeds):
        t0 = time.perf_counter()
        w.reset_env(0, s)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=0.7,
                    help="wall time of one window (each figure: the median of --repeat)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sizes", default="1,16,64")
    ap.add_argument("--no-threads", action="store_true", help="skip the all-cores column")
    ap.add_argument("--policy-episodes", type=int, default=100,
                    help="episodes of the shipped policy in the loop (0: skip)")
    ap.add_argument("--preset", default="field",
                    help="one more row: the realistic world under this world preset "
                         "(forestsim/configs/presets; 'paper' = no extra row)")
    ap.add_argument("--only-preset", action="store_true", help="measure only that row")
    args = ap.parse_args()
    # ForestVecEnv sets render_mode after VecEnv.__init__, which warns once per env
    warnings.filterwarnings("ignore", message="The `render_mode` attribute")
    sizes = [int(s) for s in args.sizes.split(",")]

    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"forestsim benchmark — {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}")
    print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          "(other jobs, e.g. a PPO training run, lower these figures)")
    print(f"peer: original simulator ≈ {ORIGINAL_STEPS_PER_S:.0f} env-steps/s, reset "
          f"{ORIGINAL_RESET_S * 1e3:.0f} ms (the original simulator, one core)\n")

    base = WorldConfig()
    configs = [
        ("default sensor, action_repeat=1", base),
        ("realistic sensor, action_repeat=1", base.with_(sensor=vars(realistic_sensor()))),
        ("default sensor, action_repeat=5", base.with_(action_repeat=5)),
        ("realistic sensor, action_repeat=5",
         base.with_(sensor=vars(realistic_sensor()), action_repeat=5)),
        ("+ A2 return model, action_repeat=5", base.with_(
            sensor={**vars(realistic_sensor()), "return_model": True}, action_repeat=5)),
    ]
    if args.preset != "paper":
        from dataclasses import replace

        from forestsim.presets import apply_preset, load_preset
        from forestsim.runs import world_for

        real = configs[3][1].to_dict()  # the realistic sensor, action_repeat=5
        field = WorldConfig.from_dict(apply_preset(real, load_preset(args.preset)))
        configs.append((f"realistic + {args.preset}, repeat=5"[:36], field))
        # the shipped policy's perception: its contract's gap closing
        shipped = world_for(str(SHIPPED_POLICY), [], False)
        configs.append((f"  + gap closing {shipped.close_gaps_m:g} m"[:36],
                        replace(field, close_gaps_m=shipped.close_gaps_m,
                                close_gaps_window_deg=shipped.close_gaps_window_deg)))
    if args.only_preset:
        configs = configs[-2:]
    import numba

    cores = numba.config.NUMBA_NUM_THREADS
    print(f"{'':49s} {'---- one thread ----':>29s}   {f'---- {cores} threads ----':>22s}")
    print(f"{'configuration':36s} {'actions':8s} {'N':>3s} {'env-steps/s':>12s} "
          f"{'decisions/s':>12s} {'× orig':>7s}   {'env-steps/s':>12s} {'× orig':>7s}")
    for name, cfg in configs:
        for mode in ("random", "forward"):
            for n in sizes:
                sps, dps = steps_per_s(cfg, n, args.seconds, mode, repeat=args.repeat)
                line = (f"{name:36s} {mode:8s} {n:3d} {sps:12,.0f} {dps:12,.0f} "
                        f"{sps / ORIGINAL_STEPS_PER_S:7.1f}")
                if not args.no_threads and n > 1:
                    tps, _ = steps_per_s(cfg, n, args.seconds, mode, threads=True,
                                         repeat=args.repeat)
                    line += f"   {tps:12,.0f} {tps / ORIGINAL_STEPS_PER_S:7.1f}"
                print(line, flush=True)
    print()
    for name, cfg in configs[:2] + configs[5:]:  # the preset rows' resets too
        t = reset_times_ms(cfg)
        med = statistics.median(t)
        print(f"reset ({name.split(',')[0]}): median {med:.2f} ms, min {min(t):.2f}, "
              f"max {max(t):.2f} over 30 seeds — {ORIGINAL_RESET_S * 1e3 / med:.0f}× faster "
              "than the original's 130 ms")
    if args.policy_episodes:
        sps, dec, ok = with_policy(args.policy_episodes)
        print(f"\nwith the shipped policy in the loop (forestsim evaluate, batch 50, "
              f"{args.policy_episodes} held-out forests, {dec:,} decisions, success {ok:.0%}): "
              f"{sps:,.0f} env-steps/s — {sps / ORIGINAL_WITH_POLICY:.0f}× the original's "
              f"{ORIGINAL_WITH_POLICY:.0f} with its policy (SB3 predict)")


if __name__ == "__main__":
    main()
