"""``forestsim sweep SWEEP.yaml``: ``forestsim train`` trials on Ray Tune.

A sweep file names a base training config, overrides shared by every trial, a grid and/or
random search over any ``--set`` key, the seeds each point is trained with, ASHA early
stopping on the held-out evaluation's success rate (``evals.jsonl``, the ``eval_seed``
forests), and a final held-out evaluation of each finished trial's ``best.zip`` on forests
of another seed (``best.zip`` was chosen on the ``eval_seed`` forests, so those would
flatter it). Each trial's run directory ``OUT/runs/NAME`` is what ``forestsim train``
writes; Tune's own records live in ``OUT/tune`` (``--resume`` continues from them), and
``OUT/summary.csv`` and ``OUT/summary.png`` rank the trials by held-out success with Wilson
95 % intervals. See ``forestsim/configs/sweep_example.yaml``.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from forestsim.cluster import connect, require_ray

EXPERIMENT = "tune"  # OUT/tune: Tune's experiment records
RANDOM_KINDS = ("uniform", "loguniform", "choice", "randint")


@dataclass
class SweepSpec:
    """A sweep file's keys (every one optional but ``grid`` or ``random``)."""

    config: str | None = None  # base TrainConfig YAML (default: forestsim/configs/ppo.yaml)
    set: list[str] = field(default_factory=list)  # KEY=VALUE overrides for every trial
    grid: dict[str, list[Any]] = field(default_factory=dict)  # every combination of these
    random: dict[str, dict[str, list[Any]]] = field(default_factory=dict)  # {uniform: [a, b]}…
    samples: int = 1  # random draws (each crossed with the grid and the seeds)
    seeds: list[int] = field(default_factory=lambda: [1])  # each point trained per seed
    asha: dict[str, float] | None = field(  # null: every trial runs to its end
        default_factory=lambda: {"grace_evals": 1, "reduction_factor": 2})
    held_out_episodes: int = 200  # forests of the final evaluation of each best.zip
    held_out_seed: int = 777  # their seed (not the training config's eval_seed)
    cpus_per_trial: int = 1

    @classmethod
    def load(cls, path: str | Path) -> SweepSpec:
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"sweep file not found: {p}")
        data = yaml.safe_load(p.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{p}: top level must be a mapping")
        names = [f.name for f in fields(cls)]
        for k in data:
            if k not in names:
                raise ValueError(f"{p}: unknown key {k}; known: {', '.join(names)}")
        spec = cls(**data)
        if not spec.grid and not spec.random and len(spec.seeds) < 2:
            raise ValueError(f"{p}: nothing to sweep: give grid, random or several seeds")
        for k, v in spec.grid.items():
            if not isinstance(v, list) or not v:
                raise ValueError(f"{p}: grid.{k} must be a non-empty list of values")
        for k, v in spec.random.items():
            if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in RANDOM_KINDS:
                raise ValueError(f"{p}: random.{k} must be one of {{{', '.join(RANDOM_KINDS)}"
                                 f": [...]}}")
        return spec

    def base(self) -> Any:
        """The TrainConfig every trial starts from; a bad key anywhere in the sweep (a
        ``set`` item or a grid value) is refused here, before Ray starts."""
        from forestsim.learn.train import DEFAULT_CONFIG, TrainConfig

        cfg = TrainConfig.load(self.config or DEFAULT_CONFIG, self.set)
        for k, values in self.grid.items():
            for v in values:
                cfg.with_overrides([_item(k, v)], flag=f"grid.{k}")
        for k, v in self.random.items():
            lo = next(iter(v.values()))[0]
            cfg.with_overrides([_item(k, lo)], flag=f"random.{k}")
        return cfg


def _item(key: str, value: Any) -> str:
    return f"{key}={json.dumps(value)}"  # JSON is YAML: the --set parser reads it back


def search_space(spec: SweepSpec, base: Any) -> dict[str, Any]:
    """Tune's ``param_space``: the grid, the random draws and the seeds, plus the base
    config (constant) that each trial applies them to."""
    from ray import tune

    space: dict[str, Any] = {k: tune.grid_search(v) for k, v in spec.grid.items()}
    for k, v in spec.random.items():
        kind, args = next(iter(v.items()))
        space[k] = tune.choice(args) if kind == "choice" else getattr(tune, kind)(*args)
    space["seed"] = tune.grid_search(list(spec.seeds))
    space["_base"] = asdict(base)
    space["_held_out"] = [spec.held_out_episodes, spec.held_out_seed]
    return space


def point(params: dict[str, Any]) -> dict[str, Any]:
    """The swept values of a trial's params (the keys that are not constant)."""
    return {k: v for k, v in params.items() if not k.startswith("_")}


def run_name(params: dict[str, Any], trial_id: str) -> str:
    """A trial's run-directory name: its swept values, readable, then Tune's trial id."""
    text = "_".join(f"{k.split('.')[-1]}={json.dumps(v)}" for k, v in point(params).items())
    return f"{re.sub(r'[^A-Za-z0-9=.,_-]+', '', text)[:80]}_{trial_id}"


def _trial(params: dict[str, Any]) -> None:
    """One Tune trial: ``forestsim train`` into ``OUT/runs/NAME`` (resumed from its
    ``latest.zip`` when Tune restarts it), each evaluation reported to Tune as it is
    written, then the held-out evaluation of ``best.zip``."""
    from ray import tune

    from forestsim.evaluate import evaluate
    from forestsim.learn.train import TrainConfig, train
    from forestsim.runs import load_policy

    ctx = tune.get_context()
    cfg = TrainConfig(**params["_base"]).with_overrides(
        [_item(k, v) for k, v in point(params).items()])
    run = Path(params["_out"]) / "runs" / run_name(params, ctx.get_trial_id())
    resume = (run / "latest.zip").exists()
    if not resume and run.exists():
        shutil.rmtree(run)  # stopped before its first checkpoint: start it again, unmixed
    evals = run / "evals.jsonl"
    seen = len(evals.read_text().splitlines()) if resume and evals.exists() else 0
    failure: list[BaseException] = []

    def work() -> None:
        try:
            train(cfg, run, resume=resume)
        except BaseException as e:  # re-raised in the trial's own thread
            failure.append(e)

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    last: dict[str, Any] = {}
    while True:
        alive = worker.is_alive()
        lines = evals.read_text().splitlines() if evals.exists() else []
        for line in lines[seen:]:
            res = json.loads(line)
            last = {"timesteps": res["timesteps"], "success_rate": res["success_rate"],
                    "run_dir": str(run)}
            tune.report(last)
        seen = len(lines)
        if not alive:
            break
        time.sleep(0.5)
    if failure:
        raise failure[0]
    episodes, seed = params["_held_out"]
    held = evaluate(load_policy(run / "best.zip"), cfg.world_config(), episodes=episodes,
                    seed=seed)
    tune.report({**last, "run_dir": str(run), "held_out_success": held["success"],
                 "held_out_episodes": held["episodes"],
                 "held_out_rate": held["success_rate"], "held_out_ci95": held["ci95"]})


def run_sweep(spec_path: str | Path, out: str | Path, resume: bool = False,
              address: str | None = None, num_cpus: int | None = None) -> list[dict]:
    """Run (or with ``resume`` continue) a sweep; its ranked table (also written to
    ``OUT/summary.csv`` and ``OUT/summary.png``)."""
    require_ray(tune=True)
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    spec = SweepSpec.load(spec_path)
    base = spec.base()
    out = Path(out).resolve()
    exp = out / EXPERIMENT
    if resume and not tune.Tuner.can_restore(str(exp)):
        raise ValueError(f"cannot resume: {out} holds no sweep")
    if not resume and exp.exists():
        raise ValueError(f"{out} already holds a sweep: choose another --out, or --resume")
    asha = None
    if spec.asha is not None:  # checked before Ray starts
        every = max(1, base.eval_every)
        # max_t beyond the last evaluation: ASHA stops a trial that reaches max_t, which
        # would cut it off before its held-out evaluation
        last = base.total_timesteps + base.n_envs * base.n_steps + every
        grace_evals = spec.asha.get("grace_evals", 1)
        if not 1 <= grace_evals <= last // every:
            raise ValueError(f"{spec_path}: asha.grace_evals must be 1 to {last // every} for "
                             f"this budget (total_timesteps / eval_every), not {grace_evals}")
        asha = {"max_t": last, "grace_period": int(grace_evals * every),
                "reduction_factor": spec.asha.get("reduction_factor", 2)}
    space = search_space(spec, base)
    space["_out"] = str(out)
    connect(address, num_cpus)
    trainable = tune.with_resources(_trial, {"cpu": spec.cpus_per_trial})
    if resume:
        tuner = tune.Tuner.restore(str(exp), trainable, resume_errored=True, param_space=space)
    else:
        scheduler = (ASHAScheduler(time_attr="timesteps", metric="success_rate", mode="max",
                                   **asha) if asha else None)
        tuner = tune.Tuner(
            trainable, param_space=space,
            tune_config=tune.TuneConfig(scheduler=scheduler, num_samples=spec.samples),
            run_config=tune.RunConfig(name=EXPERIMENT, storage_path=str(out), verbose=1))
    grid = tuner.fit()
    rows = summary_rows(grid, exp)
    write_summary(rows, out)
    return rows


def summary_rows(grid: Any, experiment: Path) -> list[dict]:
    """One row per trial, ranked: finished trials by held-out success (then the interval's
    lower end), then the trials ASHA stopped or that failed, by their last evaluation."""
    # the trial states Tune saved tell ASHA's stop (TERMINATED) from the trials of an
    # interrupted sweep (saved RUNNING or PENDING; the ResultGrid calls them terminated)
    from ray.tune import ExperimentAnalysis

    states = {t.path: t.status for t in ExperimentAnalysis(str(experiment)).trials}
    rows = []
    for r in grid:
        state = states.get(r.path)
        m = r.metrics or {}
        row: dict[str, Any] = {k: json.dumps(v) for k, v in point(r.config).items()}
        held = "held_out_episodes" in m
        status = ("error" if r.error else "finished" if held
                  else "stopped early" if state == "TERMINATED" else "interrupted")
        lo, hi = m["held_out_ci95"] if held else (None, None)
        row.update(status=status, timesteps=m.get("timesteps"),
                   eval_success_rate=m.get("success_rate"),
                   held_out_success=m.get("held_out_success"),
                   held_out_episodes=m.get("held_out_episodes"),
                   held_out_rate=m.get("held_out_rate"), ci95_low=lo, ci95_high=hi,
                   run_dir=m.get("run_dir"))
        rows.append(row)
    rows.sort(key=lambda r: (r["held_out_rate"] is None,
                             -(r["held_out_rate"] or 0.0), -(r["ci95_low"] or 0.0),
                             -(r["eval_success_rate"] or 0.0), r["run_dir"] or ""))
    for i, r in enumerate(rows, 1):
        r["rank"] = i
    return rows


def write_summary(rows: list[dict], out: Path) -> None:
    """``summary.csv`` (one row per trial, ranked) and ``summary.png`` (held-out success
    with its 95 % interval per finished trial)."""
    keys = ["rank"] + [k for k in rows[0] if k != "rank"] if rows else ["rank"]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r["held_out_rate"] is not None]
    fig, ax = plt.subplots(figsize=(7, 1.2 + 0.35 * max(1, len(done))))
    for i, r in enumerate(done):
        rate = 100 * r["held_out_rate"]
        err = [[max(0.0, rate - 100 * r["ci95_low"])], [max(0.0, 100 * r["ci95_high"] - rate)]]
        ax.errorbar(rate, i, xerr=err,
                    fmt="o", color="C0", capsize=3)
    ax.set_yticks(range(len(done)))
    ax.set_yticklabels([Path(r["run_dir"]).name for r in done], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("held-out success (%), Wilson 95 % interval")
    ax.set_title(f"{len(done)} finished of {len(rows)} trials")
    fig.tight_layout()
    fig.savefig(out / "summary.png", dpi=100)
    plt.close(fig)


def format_summary(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        if r["held_out_rate"] is not None:
            what = (f"held-out {r['held_out_success']}/{r['held_out_episodes']} "
                    f"({100 * r['held_out_rate']:.1f} %, CI {100 * r['ci95_low']:.1f}–"
                    f"{100 * r['ci95_high']:.1f})")
        else:
            what = f"{r['status']} at step {r['timesteps']}, eval {r['eval_success_rate']}"
        lines.append(f"{r['rank']:3d}. {Path(r['run_dir'] or '?').name}: {what}")
    return "\n".join(lines)
