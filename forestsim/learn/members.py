"""``python -m forestsim.learn.members P.onnx#MEMBER --out RUN``: a member of an exported
policy written out as a run folder (``best.zip``, ``config.yaml``, ``best.json``) that
``forestsim export`` takes like any trained member — so a shipped ensemble's members can join
a new one (the weights are copied by :mod:`forestsim.learn.warmstart`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from forestsim.learn.warmstart import load_onnx_actor


def extract_member(spec: str, run_dir: str | Path) -> Path:
    """Write the actor ``P.onnx#K`` out as a run folder (``best.zip``, ``config.yaml``,
    ``best.json``) that ``forestsim export`` takes like any trained member — so a shipped
    ensemble's members can join a new one. The world is the file's ``forestsim.world``, the
    training configuration its ``forestsim.train``; the member's own count of labelled
    decisions is not in the file, so ``best.json`` records 0 and names the source."""
    import yaml
    from stable_baselines3 import PPO

    from forestsim.learn.train import TrainConfig, policy_class, policy_kwargs
    from forestsim.learn.vecenv import ForestVecEnv
    from forestsim.runs import onnx_metadata

    path = spec.partition("#")[0]
    if not Path(path).exists():
        raise FileNotFoundError(f"policy file not found: {path}")
    meta = onnx_metadata(path)
    train = json.loads(meta.get("forestsim.train", "{}"))
    train["world"] = json.loads(meta["forestsim.world"])
    train["init_from"] = None
    cfg = TrainConfig(**train)
    venv = ForestVecEnv(1, cfg.world_config(), seed=0)
    model = PPO(policy_class(cfg), venv, device="cpu", policy_kwargs=policy_kwargs(cfg))
    loaded = load_onnx_actor(model.policy, spec)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    model.save(str(run / "best.zip"))
    (run / "config.yaml").write_text(yaml.safe_dump(
        {"train": train, "commit": meta.get("flightd.training_commit", "unknown"),
         "source": Path(loaded).name}, sort_keys=False))
    (run / "best.json").write_text(json.dumps({"samples": 0, "source": Path(loaded).name}))
    return run


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m forestsim.learn.members",
                                 description="write a member of an exported policy out as a "
                                             "run folder (best.zip) for forestsim export")
    ap.add_argument("member", help="P.onnx#INDEX or P.onnx#NAME")
    ap.add_argument("--out", required=True, help="the run folder to write")
    a = ap.parse_args(argv)
    try:
        run = extract_member(a.member, a.out)
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"members: error: {e}", file=sys.stderr)
        return 2
    print(f"{a.member} -> {run}/best.zip")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
