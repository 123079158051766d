"""What each of the real forest's world switches costs a policy: one row per switch, alone.

The ``field`` world preset (``forestsim/configs/presets/field.yaml``) turns on every switch
at once. This flies a policy (default: the shipped one) and the shield-only reference pilot
(:mod:`forestsim.baselines`, full speed ahead through the same policy's shield) through the
same held-out forests in the ``paper`` world, then with each group of the preset's switches
alone, then with all of them, and prints success at 30 m and 48 m, collisions and timeouts
with each row's change against ``paper`` — so the switch that costs the most is read off.

Run: ``python benchmarks/bench_field.py [POLICY.onnx] [--episodes 300] [--seed 2024]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from flightd.config import SHIPPED_POLICY
from forestsim.baselines import baseline_file
from forestsim.evaluate import evaluate
from forestsim.presets import load_preset, preset_path
from forestsim.runs import load_policy, world_for

# the preset's switches, grouped as they act together (each group's keys, by section)
GROUPS = {
    "irregular trunks": {"forest": ("trunk_irregularity",)},
    "leaning trunks": {"forest": ("trunk_lean_deg",)},
    "clustered stems": {"forest": ("cluster_prob",)},
    "low branches": {"forest": ("branch_prob", "branch_length_m", "branch_radius_m")},
    "shrubs": {"forest": ("shrubs_per_cell", "shrub_radius_m", "shrub_density_per_m2",
                          "twig_radius_m")},
    "ground returns (tilt, slope, undulation)": {
        "sensor": ("ground_returns", "tilt_from_acceleration"),
        "forest": ("terrain_grade", "terrain_undulation_m", "terrain_wavelength_m")},
    "A2 return model (range, width, min range)": {
        "sensor": ("return_model", "return_range_full_m", "return_prob_at_max",
                   "return_width_full_deg", "return_ground_full_m")},
    "estimate errors (visual odometry)": {"estimate": ("preset",)},
}


def subset(preset: dict, keys: dict) -> dict:
    """The part of ``preset`` whose keys ``keys`` names (sections absent from it: none)."""
    out = {}
    for section, names in keys.items():
        vals = {k: v for k, v in (preset.get(section) or {}).items() if k in names}
        if vals:
            out[section] = vals
    return out


def rows_for(preset: str) -> list[tuple[str, dict | None]]:
    full = load_preset(preset)
    rows: list[tuple[str, dict | None]] = [("paper (no switch)", None)]
    rows += [(name, subset(full, keys)) for name, keys in GROUPS.items() if subset(full, keys)]
    covered = {(s, k) for keys in GROUPS.values() for s, names in keys.items() for k in names}
    missing = [f"{s}.{k}" for s, d in full.items() for k in d if (s, k) not in covered]
    if missing:
        raise SystemExit(f"bench_field: preset keys in no group: {', '.join(missing)}")
    rows.append((f"all of {preset}", full))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("policy", nargs="?", default=str(SHIPPED_POLICY))
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--preset", default="field")
    ap.add_argument("--json", action="store_true",
                    help="also one JSON line per row (with the collisions by obstacle kind)")
    a = ap.parse_args()
    pilots = {"policy": load_policy(a.policy)}
    with baseline_file("shield", a.policy) as path:
        pilots["shield only"] = load_policy(path)
    print(f"{Path(a.policy).resolve().name} and shield-only: {a.episodes} held-out forests (seed "
          f"{a.seed}) per row, switches of {preset_path(a.preset)}")
    print(f"{'world':44s} {'policy @30':>10s} {'Δ':>6s} {'@48':>6s} {'coll':>5s} {'t/o':>4s}"
          f"   {'shield @30':>10s} {'Δ':>6s} {'@48':>6s} {'coll':>5s} {'t/o':>4s}")
    base: dict[str, float] = {}
    for name, part in rows_for(a.preset):
        world = world_for(a.policy, preset=part)
        cells = []
        for who, act in pilots.items():
            t0 = time.time()
            r = evaluate(act, world, episodes=a.episodes, seed=a.seed)
            base.setdefault(who, r["success_rate"])
            cells.append(f"{100 * r['success_rate']:9.1f}% "
                         f"{100 * (r['success_rate'] - base[who]):+6.1f} "
                         f"{100 * r['success_rate_48m']:5.1f}% {r['collision']:5d} "
                         f"{r['timeout']:4d}")
            if a.json:
                print(json.dumps({"world": name, "pilot": who, "wall_s": time.time() - t0,
                                  **{k: r[k] for k in ("episodes", "success_rate",
                                                       "success_rate_48m", "collision",
                                                       "timeout", "out_of_bounds",
                                                       "collision_by_kind",
                                                       "contact_speed_m_s_median")}}))
        print(f"{name:44s} {cells[0]}   {cells[1]}", flush=True)


if __name__ == "__main__":
    main()
