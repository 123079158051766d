"""``forestsim`` command line: train, evaluate, export, render (and sitl, see forestsim.sitl)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from forestsim.config import WorldConfig


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


def _run_meta(checkpoint: str | Path) -> dict:
    """The ``config.yaml`` of the run a checkpoint belongs to (beside it, or one level up
    for ``checkpoints/step_N.zip``); empty when there is none."""
    ckpt = Path(checkpoint)
    for cfg_file in (ckpt.parent / "config.yaml", ckpt.parent.parent / "config.yaml"):
        if cfg_file.exists():
            import yaml

            return yaml.safe_load(cfg_file.read_text()) or {}
    return {}


def _world_for(policy: str | None, overrides: list[str], clean_sensor: bool) -> WorldConfig:
    """The world a policy was trained in (from its ONNX metadata), with overrides."""
    from dataclasses import replace

    from forestsim.config import SensorConfig
    from forestsim.train import TrainConfig

    world: dict = {}
    if policy and policy.endswith(".onnx") and Path(policy).exists():
        import onnxruntime as ort

        meta = ort.InferenceSession(policy, providers=["CPUExecutionProvider"]) \
            .get_modelmeta().custom_metadata_map
        if "forestsim.world" in meta:
            world = json.loads(meta["forestsim.world"])
    elif policy and policy.endswith(".zip"):
        world = _run_meta(policy).get("train", {}).get("world", {})
    tc = TrainConfig(world=world)
    for item in overrides:
        tc = tc.override(item if item.startswith("world.") else "world." + item)
    wc = tc.world_config()
    if clean_sensor:
        wc = replace(wc, sensor=SensorConfig(samples_per_rev=wc.sensor.samples_per_rev))
    return wc


def _overridden(cfg: Any, items: list[str] | None, what: str) -> Any:
    """A frozen config dataclass with ``KEY=VALUE`` (YAML value) overrides applied."""
    from dataclasses import fields, replace

    import yaml

    names = {f.name for f in fields(cfg)}
    for item in items or []:
        key, _, raw = item.partition("=")
        if key not in names or not raw:
            raise UserError(f"unknown {what} parameter {item!r} (known: {sorted(names)})")
        cfg = replace(cfg, **{key: yaml.safe_load(raw)})
    return cfg


def cmd_train(a: argparse.Namespace) -> int:
    from forestsim.train import DEFAULT_CONFIG, TrainConfig, train

    if a.resume:
        run = Path(a.resume)
        if not (run / "latest.zip").exists():
            raise UserError(f"cannot resume: {run / 'latest.zip'} does not exist")
        import yaml

        saved = yaml.safe_load((run / "config.yaml").read_text())["train"]
        cfg = TrainConfig(**saved)
        for item in a.set or []:
            cfg = cfg.override(item)
        train(cfg, run, resume=True)
        return 0
    cfg = TrainConfig.load(a.config or DEFAULT_CONFIG, a.set)
    run = Path(a.run_dir)
    train(cfg, run)
    print(f"trained: {run}/best.zip  (export with: forestsim export {run}/best.zip --out P.onnx)")
    return 0


def cmd_imitate(a: argparse.Namespace) -> int:
    from forestsim.imitation import ImitationConfig, imitate
    from forestsim.train import DEFAULT_CONFIG, TrainConfig

    cfg = TrainConfig.load(a.config or DEFAULT_CONFIG, a.set)
    icfg = _overridden(ImitationConfig(), a.imitation, "imitation")
    run = imitate(cfg, icfg, a.run_dir)
    print(f"student: {run}/best.zip  (fine-tune: forestsim train --set init_from={run}/best.zip)")
    return 0


def cmd_evaluate(a: argparse.Namespace) -> int:
    from forestsim.evaluate import evaluate, format_table, load_policy

    if not Path(a.policy).exists():
        raise UserError(f"policy file not found: {a.policy}")
    world = _world_for(a.policy, a.world or [], a.clean_sensor)
    if a.goal is not None:
        from dataclasses import replace

        world = replace(world, task=replace(world.task, goal_x_m=a.goal))
    act = load_policy(a.policy)
    res = evaluate(act, world, episodes=a.episodes, seed=a.seed, batch=a.batch)
    if a.json:
        print(json.dumps(res))
    else:
        print(format_table(res))
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    from forestsim.export import export_onnx, max_abs_difference
    from forestsim.shield import ShieldConfig
    from forestsim.train import TrainConfig

    ckpts = [Path(c) for c in a.checkpoint]
    for c in ckpts:
        if not c.exists():
            raise UserError(f"checkpoint not found: {c}")
    if any(c.suffix == ".onnx" for c in ckpts):
        return _reshield(a, ckpts)
    ckpt = ckpts[0]
    meta = _run_meta(ckpt)
    train_cfg: dict = meta.get("train", {})
    commit = meta.get("commit", "unknown")
    tc = TrainConfig(**train_cfg) if train_cfg else TrainConfig()
    member = ckpts if len(ckpts) > 1 else ckpt
    shield = _overridden(ShieldConfig(), a.shield_set, "shield") \
        if a.shield or a.shield_set else None
    world = tc.world_config()
    contract = export_onnx(member, a.out, world, commit=commit, seed=tc.seed,
                           train_config=train_cfg or None, shield=shield)
    diff = max_abs_difference(member, a.out, shield=shield, world=world)
    print(f"exported {a.out}: {contract.n_beams} beams, {contract.decision_rate_hz:g} Hz, "
          f"max |torch - onnx| = {diff:.2e}")
    return 0 if diff <= 1e-5 else 1


def _reshield(a: argparse.Namespace, files: list[Path]) -> int:
    """``forestsim export POLICY.onnx --out NEW.onnx --shield-set ...``: one more shield."""
    from forestsim.export import reshield_onnx
    from forestsim.shield import ShieldConfig

    if len(files) != 1:
        raise UserError("an exported .onnx policy is re-shielded alone (one file, no .zip)")
    shield = _overridden(ShieldConfig(), a.shield_set, "shield")
    reshield_onnx(files[0], a.out, shield)
    print(f"exported {a.out}: {files[0].name} followed by the shield {shield.to_dict()}")
    return 0


def cmd_render(a: argparse.Namespace) -> int:
    from forestsim.env import EVAL_DOMAIN
    from forestsim.evaluate import load_policy
    from forestsim.render import render_frame, save_flight_png, save_gif
    from forestsim.world import OUTCOMES, RUNNING, BatchWorld

    world_cfg = _world_for(a.policy, a.world or [], a.clean_sensor)
    act = load_policy(a.policy)
    w = BatchWorld(world_cfg, 1)
    w.reset_env(0, np.random.SeedSequence([EVAL_DOMAIN, a.seed, a.episode]))
    path = [w.pos[0].copy()]
    frames = []
    gif = a.out.endswith(".gif")
    k = 0
    while w.outcome[0] == RUNNING:
        w.step(act(w.observation()[:1]))
        path.append(w.pos[0].copy())
        if gif and k % a.every == 0:
            frames.append(render_frame(w, 0, np.array(path), dpi=60))
        k += 1
    outcome = OUTCOMES[int(w.outcome[0])]
    xy, r = w.forest_of(0)
    if gif:
        frames.append(render_frame(w, 0, np.array(path), dpi=60))
        save_gif(a.out, frames)
    else:
        from forestsim.render import _rays

        save_flight_png(a.out, xy, r, np.array(path), outcome, world_cfg.task.goal_x_m,
                        title=f"{Path(a.policy).name}: forest {a.seed}/{a.episode} — {outcome}, "
                              f"{w.steps[0] * world_cfg.drone.dt_s:.1f} s",
                        radius=world_cfg.drone.drone_radius_m, rays=_rays(w, 0))
    print(f"{a.out}: {outcome} at x = {w.pos[0, 0]:.1f} m")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="forestsim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="PPO training (stable-baselines3)")
    t.add_argument("--config", help="TrainConfig YAML (default: configs/ppo.yaml)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a parameter")
    t.add_argument("--run-dir", default="runs/ppo", help="where checkpoints and logs go")
    t.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its latest.zip")
    t.set_defaults(func=cmd_train)

    m = sub.add_parser("imitate", help="DAgger from the privileged expert into the PPO actor")
    m.add_argument("--config", help="TrainConfig YAML (networks and world)")
    m.add_argument("--set", action="append", metavar="KEY=VALUE", help="TrainConfig override")
    m.add_argument("--imitation", action="append", metavar="KEY=VALUE",
                   help="ImitationConfig override, e.g. rounds=8")
    m.add_argument("--run-dir", default="runs/dagger")
    m.set_defaults(func=cmd_imitate)

    e = sub.add_parser("evaluate", help="success rate over held-out forests")
    e.add_argument("policy", help="ONNX file or SB3 .zip checkpoint")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--batch", type=int, default=50)
    e.add_argument("--goal", type=float, default=None, help="success distance (default 30 m)")
    e.add_argument("--world", action="append", metavar="KEY=VALUE",
                   help="world override, e.g. sensor.noise_std_m=0.05")
    e.add_argument("--clean-sensor", action="store_true", help="turn all sensor realism off")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=cmd_evaluate)

    x = sub.add_parser("export", help="SB3 checkpoint(s) -> ONNX with the policy contract")
    x.add_argument("checkpoint", nargs="+",
                   help="SB3 .zip; several = an ensemble (mean of their actions); or one "
                        "exported .onnx policy, to append one more shield (--shield-set)")
    x.add_argument("--out", required=True)
    x.add_argument("--shield", action="store_true",
                   help="append the velocity shield (forestsim.shield) to the exported graph")
    x.add_argument("--shield-set", action="append", metavar="KEY=VALUE",
                   help="shield parameter (implies --shield), e.g. reaction_s=0.6")
    x.set_defaults(func=cmd_export)

    r = sub.add_parser("render", help="PNG or GIF of one evaluation flight")
    r.add_argument("policy")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--episode", type=int, default=0)
    r.add_argument("--out", default="flight.png", help=".png (still) or .gif (animation)")
    r.add_argument("--every", type=int, default=2, help="GIF: one frame every N decisions")
    r.add_argument("--world", action="append", metavar="KEY=VALUE")
    r.add_argument("--clean-sensor", action="store_true")
    r.set_defaults(func=cmd_render)

    try:
        from forestsim.sitl.cli import add_sitl_parser
    except ImportError:
        pass
    else:
        add_sitl_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"forestsim: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:
        print(f"forestsim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
