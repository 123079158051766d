"""``forestsim`` command line: train, evaluate, export, render (and sitl, see forestsim.sitl)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from flightd import overrides
from forestsim.presets import DEFAULT_PRESET
from forestsim.runs import run_meta, world_for
from forestsim.sim.compiled import announce_compile

LOCAL_RAY = "local"  # ``--ray`` without a value: a Ray started here, on loopback


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


def cmd_train(a: argparse.Namespace) -> int:
    from forestsim.learn.train import TrainConfig, train

    if a.resume:
        if a.preset is not None:
            raise UserError("--preset sets a new run's world; a resumed run keeps its own")
        run = Path(a.resume)
        if not (run / "latest.zip").exists():
            raise UserError(f"cannot resume: {run / 'latest.zip'} does not exist")
        import yaml

        saved = yaml.safe_load((run / "config.yaml").read_text())["train"]
        cfg = TrainConfig(**saved).with_overrides(a.set)
        announce_compile()
        train(cfg, run, resume=True)
        return 0
    cfg = _train_config(a)
    run = _fresh_run_dir(a.run_dir, resumable=True)
    announce_compile()
    train(cfg, run)
    print(f"trained: {run}/best.zip  (export with: forestsim export {run}/best.zip --out P.onnx)")
    print(f"learning curve: {run}/learning_curve.png")
    return 0


def _train_config(a: argparse.Namespace):
    """The TrainConfig of ``--config``, its world under ``--preset``, then ``--set``."""
    from forestsim.learn.train import DEFAULT_CONFIG, TrainConfig

    cfg = TrainConfig.load(a.config or DEFAULT_CONFIG)
    return (cfg if a.preset is None else cfg.with_preset(a.preset)).with_overrides(a.set)


def _fresh_run_dir(path: str, resumable: bool) -> Path:
    """``path``, refused when it already holds a run (two runs must not mix their files)."""
    run = Path(path)
    if (run / "config.yaml").exists():
        hint = f"; continue it with --resume {run}" if resumable else ""
        raise UserError(f"{run} already holds a run: choose another --run-dir{hint}")
    return run


def cmd_imitate(a: argparse.Namespace) -> int:
    from forestsim.learn.imitation import ImitationConfig, imitate

    cfg = _train_config(a)
    icfg = overrides.apply_to_dataclass(ImitationConfig(), a.imitation, flag="--imitation",
                                        what="imitation parameter")
    run_dir = _fresh_run_dir(a.run_dir, resumable=False)
    announce_compile()
    run = imitate(cfg, icfg, run_dir)
    print(f"student: {run}/best.zip  (fine-tune: forestsim train --set init_from={run}/best.zip)")
    print(f"learning curve: {run}/learning_curve.png")
    return 0


def cmd_evaluate(a: argparse.Namespace) -> int:
    if a.baseline is None:
        if a.policy is None:
            raise UserError("evaluate: give a POLICY file or --baseline forward|shield")
        return _evaluate(a, a.policy)
    from forestsim.baselines import baseline_file

    if a.policy is not None:
        raise UserError(f"evaluate: --baseline {a.baseline} flies a reference pilot: give no "
                        f"POLICY (its world and shield come from --reference)")
    if not Path(a.reference).exists():
        raise UserError(f"reference policy not found: {a.reference}")
    with baseline_file(a.baseline, a.reference) as path:
        return _evaluate(a, str(path))


def _evaluate(a: argparse.Namespace, policy: str) -> int:
    from forestsim.evaluate import EvaluationInterrupted, evaluate, format_table
    from forestsim.runs import load_policy

    if not Path(policy).exists():
        raise UserError(f"policy file not found: {policy}")
    act = load_policy(policy)
    world = world_for(policy, a.world, a.clean_sensor, preset=a.preset)
    if a.goal is not None:
        from dataclasses import replace

        world = replace(world, task=replace(world.task, goal_x_m=a.goal))
    announce_compile()
    name = a.policy if a.baseline is None else f"the {a.baseline} baseline"
    print(f"evaluating {name}: {a.episodes} episodes, seed {a.seed}, preset "
          f"{a.preset or DEFAULT_PRESET} (Ctrl-C prints the "
          "episodes flown so far)", file=sys.stderr, flush=True)
    try:
        if a.ray is None:
            res = evaluate(act, world, episodes=a.episodes, seed=a.seed, batch=a.batch)
        else:
            from forestsim.cluster.shards import evaluate_sharded

            res = evaluate_sharded(policy, world, episodes=a.episodes, seed=a.seed,
                                   batch=a.batch, shard=a.shard_size,
                                   address=None if a.ray == LOCAL_RAY else a.ray,
                                   num_cpus=a.workers)
        status = 0
    except EvaluationInterrupted as e:
        res, status = e.result, 130
        print(f"forestsim: interrupted: {res['episodes']} of {a.episodes} episodes flown",
              file=sys.stderr)
    print(json.dumps(res) if a.json else format_table(res), flush=True)
    return status


def cmd_sweep(a: argparse.Namespace) -> int:
    from forestsim.cluster.sweep import format_summary, run_sweep

    announce_compile()
    rows = run_sweep(a.sweep, a.out, resume=a.resume,
                     address=None if a.ray == LOCAL_RAY else a.ray, num_cpus=a.workers)
    print(format_summary(rows))
    print(f"summary: {Path(a.out) / 'summary.csv'}, {Path(a.out) / 'summary.png'}")
    if any(r["status"] == "interrupted" for r in rows):
        print(f"forestsim: interrupted (continue with: forestsim sweep {a.sweep} --out {a.out} "
              "--resume)", file=sys.stderr)
        return 130
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    from forestsim.learn.export import export_onnx, max_abs_difference
    from forestsim.learn.train import TrainConfig

    for flag, given in (("--world-of", a.world_of is not None), ("--world", bool(a.world))):
        if given and (a.baseline is not None or any(c.endswith(".onnx") for c in a.checkpoint)):
            raise UserError(f"export: {flag} is for checkpoints (.zip), not --baseline or an "
                            ".onnx policy (which keep their own world)")
    if a.baseline is not None:
        return _export_baseline(a)
    if not a.checkpoint:
        raise UserError("export: give a checkpoint (or --baseline forward|shield)")
    ckpts = [Path(c) for c in a.checkpoint]
    for c in ckpts:
        if not c.exists():
            raise UserError(f"checkpoint not found: {c}")
    if any(c.suffix == ".onnx" for c in ckpts):
        return _reshield(a, ckpts)
    ckpt = ckpts[0]
    meta = run_meta(ckpt)
    train_cfg: dict = meta.get("train", {})
    commit = meta.get("commit", "unknown")
    tc = TrainConfig(**train_cfg) if train_cfg else TrainConfig()
    member = ckpts if len(ckpts) > 1 else ckpt
    shield = _shield(a) if a.shield or a.shield_set else None
    world = tc.world_config()
    if a.world_of is not None:
        from forestsim.runs import onnx_metadata

        if not Path(a.world_of).exists():
            raise UserError(f"--world-of: policy not found: {a.world_of}")
        if "forestsim.world" not in onnx_metadata(a.world_of):
            raise UserError(f"--world-of: {a.world_of} records no world (forestsim.world)")
        world = world_for(a.world_of, a.world, flag="--world")
    elif a.world:  # the run's own training world, changed
        world = world_for(str(ckpt), a.world, flag="--world")
    contract = export_onnx(member, a.out, world, commit=commit, seed=tc.seed,
                           train_config=train_cfg or None, shield=shield)
    diff = max_abs_difference(member, a.out, shield=shield, world=world)
    print(f"exported {a.out}: {contract.n_beams} beams, {contract.decision_rate_hz:g} Hz, "
          f"max |torch - onnx| = {diff:.2e}")
    return 0 if diff <= 1e-5 else 1


def _export_baseline(a: argparse.Namespace) -> int:
    """``forestsim export --baseline forward|shield --out F.onnx``: a reference pilot."""
    from forestsim.baselines import export_baseline

    if a.checkpoint or a.shield or a.shield_set:
        raise UserError(f"export: --baseline {a.baseline} takes no checkpoint and no shield "
                        "option (its shield is --reference's)")
    if not Path(a.reference).exists():
        raise UserError(f"reference policy not found: {a.reference}")
    contract = export_baseline(a.baseline, a.out, a.reference)
    print(f"exported {a.out}: the {a.baseline} baseline, {contract.n_beams} beams, "
          f"{contract.decision_rate_hz:g} Hz, world and shield of "
          f"{Path(a.reference).resolve().name}")
    return 0


def _reshield(a: argparse.Namespace, files: list[Path]) -> int:
    """``forestsim export POLICY.onnx --out NEW.onnx --shield-set ...``: one more shield."""
    from forestsim.learn.export import reshield_onnx

    if len(files) != 1:
        raise UserError("an exported .onnx policy is re-shielded alone (one file, no .zip)")
    shield = _shield(a)
    reshield_onnx(files[0], a.out, shield)
    print(f"exported {a.out}: {files[0].name} followed by the shield {shield.to_dict()}")
    return 0


def _shield(a: argparse.Namespace):
    from forestsim.sim.shield import ShieldConfig

    return overrides.apply_to_dataclass(ShieldConfig(), a.shield_set, flag="--shield-set",
                                        what="shield parameter")


def cmd_render(a: argparse.Namespace) -> int:
    from forestsim.learn.env import EVAL_DOMAIN
    from forestsim.runs import load_policy
    from forestsim.sim.render import render_frame, save_flight_png, save_gif
    from forestsim.sim.world import OUTCOMES, RUNNING, BatchWorld

    world_cfg = world_for(a.policy, a.world or [], a.clean_sensor, preset=a.preset)
    act = load_policy(a.policy)
    announce_compile()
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
        from forestsim.sim.render import _closed, _rays

        save_flight_png(a.out, xy, r, np.array(path), outcome, world_cfg.task.goal_x_m,
                        title=f"{Path(a.policy).name}: forest {a.seed}/{a.episode} — {outcome}, "
                              f"{w.steps[0] * world_cfg.drone.dt_s:.1f} s",
                        radius=world_cfg.drone.drone_radius_m, rays=_rays(w, 0),
                        kinds=w.kinds_of(0), closed=_closed(w, 0))
    print(f"{a.out}: {outcome} at x = {w.pos[0, 0]:.1f} m")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="forestsim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="PPO training (stable-baselines3)")
    t.add_argument("--config", help="TrainConfig YAML (default: forestsim/configs/ppo.yaml)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a parameter")
    t.add_argument("--run-dir", default="runs/ppo", help="where checkpoints and logs go")
    t.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its latest.zip")
    _preset_option(t)
    t.set_defaults(func=cmd_train)

    m = sub.add_parser("imitate", help="DAgger from the privileged expert into the PPO actor")
    m.add_argument("--config", help="TrainConfig YAML (networks and world)")
    m.add_argument("--set", action="append", metavar="KEY=VALUE", help="TrainConfig override")
    m.add_argument("--imitation", action="append", metavar="KEY=VALUE",
                   help="ImitationConfig override, e.g. rounds=8")
    m.add_argument("--run-dir", default="runs/dagger")
    _preset_option(m)
    m.set_defaults(func=cmd_imitate)

    e = sub.add_parser("evaluate", help="success rate over held-out forests")
    e.add_argument("policy", nargs="?", help="ONNX file or SB3 .zip checkpoint")
    _baseline_options(e)
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--batch", type=int, default=50)
    e.add_argument("--goal", type=float, default=None, help="success distance (default 30 m)")
    e.add_argument("--world", action="append", metavar="KEY=VALUE",
                   help="world override, e.g. sensor.noise_std_m=0.05")
    e.add_argument("--clean-sensor", action="store_true", help="turn all sensor realism off")
    _preset_option(e)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.add_argument("--ray", nargs="?", const=LOCAL_RAY, metavar="auto|ADDRESS",
                   help="run the forests as Ray tasks in shards: alone, a local Ray started "
                        "here; 'auto' or an address, that cluster (pip install 'flightd[cluster]')")
    e.add_argument("--shard-size", type=int, default=None,
                   help="--ray: forests per Ray task (default: forestsim.cluster.shards)")
    e.add_argument("--workers", type=int, default=None,
                   help="--ray without an address: CPUs of the local Ray (default: all)")
    e.set_defaults(func=cmd_evaluate)

    w = sub.add_parser("sweep", help="forestsim train trials on Ray Tune (grid/random, ASHA)")
    w.add_argument("sweep", help="sweep YAML, e.g. forestsim/configs/sweep_example.yaml")
    w.add_argument("--out", default="runs/sweep", help="trial run dirs, Tune records, summary")
    w.add_argument("--resume", action="store_true", help="continue the interrupted sweep in --out")
    w.add_argument("--ray", default=LOCAL_RAY, metavar="auto|ADDRESS",
                   help="a running Ray cluster (default: a local Ray started here)")
    w.add_argument("--workers", type=int, default=None,
                   help="local Ray: CPUs (default: all); each trial takes cpus_per_trial")
    w.set_defaults(func=cmd_sweep)

    x = sub.add_parser("export", help="SB3 checkpoint(s) -> ONNX with the policy contract")
    x.add_argument("checkpoint", nargs="*",
                   help="SB3 .zip; several = an ensemble (mean of their actions); or one "
                        "exported .onnx policy, to append one more shield (--shield-set)")
    x.add_argument("--out", required=True)
    _baseline_options(x)
    x.add_argument("--shield", action="store_true",
                   help="append the velocity shield (forestsim.sim.shield) to the exported graph")
    x.add_argument("--shield-set", action="append", metavar="KEY=VALUE",
                   help="shield parameter (implies --shield), e.g. reaction_s=0.6")
    # members fine-tuned in another world (--preset field) keep the policy's own world
    x.add_argument("--world-of", metavar="POLICY.onnx",
                   help="record this policy's world (what evaluate flies by default), not "
                        "the first checkpoint's training world")
    x.add_argument("--world", action="append", metavar="KEY=VALUE",
                   help="change the recorded world (after --world-of), and with it the "
                        "contract, e.g. close_gaps_m=0.6: the perception the policy flies with")
    x.set_defaults(func=cmd_export)

    r = sub.add_parser("render", help="PNG or GIF of one evaluation flight")
    r.add_argument("policy")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--episode", type=int, default=0)
    r.add_argument("--out", default="flight.png", help=".png (still) or .gif (animation)")
    r.add_argument("--every", type=int, default=2, help="GIF: one frame every N decisions")
    r.add_argument("--world", action="append", metavar="KEY=VALUE")
    r.add_argument("--clean-sensor", action="store_true")
    _preset_option(r)
    r.set_defaults(func=cmd_render)

    try:
        from forestsim.sitl.cli import add_sitl_parser
    except ImportError:
        pass
    else:
        add_sitl_parser(sub)
    return p


def _preset_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", metavar="paper|field|FILE.yaml", default=None,
                   help="world preset laid over the world (forestsim/configs/presets; "
                        f"default {DEFAULT_PRESET}: the world unchanged), before --world/--set")


def _baseline_options(p: argparse.ArgumentParser) -> None:
    from flightd.config import SHIPPED_POLICY
    from forestsim.baselines import BASELINES

    p.add_argument("--baseline", choices=BASELINES,
                   help="a reference pilot instead of a policy (forestsim.baselines): forward "
                        "= full speed ahead, no shield; shield = the same through the shield")
    p.add_argument("--reference", default=str(SHIPPED_POLICY), metavar="POLICY.onnx",
                   help="--baseline: the policy whose world and shield it takes "
                        "(default: the shipped policy)")


# top-level modules of the ``[sim]`` extra (pyproject.toml) that forestsim's commands import
SIM_MODULES = frozenset({"torch", "gymnasium", "stable_baselines3", "onnx", "pymavlink",
                         "scipy", "numba", "matplotlib", "PIL", "tqdm", "rich"})


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args) or 0)
    except (UserError, FileNotFoundError, ValueError) as exc:
        return _fail(str(exc))
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] == "ray":
            from forestsim.cluster import EXTRA

            return _fail(f"--ray and sweep need Ray: pip install '{EXTRA}' ({exc})")
        if (exc.name or "").split(".")[0] not in SIM_MODULES:
            raise
        return _fail(f"this command needs the simulator: pip install 'flightd[sim]' "
                     f"(missing module {exc.name!r})")
    except KeyboardInterrupt:
        print("forestsim: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader (e.g. ``| head``) has gone: no more output, no traceback at exit
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _fail(message: str) -> int:
    print(f"forestsim: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
