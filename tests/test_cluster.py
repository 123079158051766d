"""forestsim on Ray: a real local Ray (loopback head, no dashboard) runs evaluation shards
and a Tune sweep; without Ray, ``--ray`` is one line naming the extra."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "policies" / "forest_v2.onnx"


LONGER = """\
set: [total_timesteps=2048, n_envs=4, n_steps=64, batch_size=64, n_epochs=1, eval_every=256,
      eval_episodes=2, checkpoint_every=256, progress_bar=false, world.task.max_time_s=3]
grid:
  log_std_schedule: [[-0.5, -0.5]]
asha: {grace_evals: 100}  # a sweep-file error, refused (see below); overridden here
held_out_episodes: 2
cpus_per_trial: 2
"""


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_where_its_trial_stopped(tmp_path):
    # first in the file: its own Ray in a subprocess, before this module starts one in-process
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'flightd[cluster]')")
    import signal
    import time

    spec, out = tmp_path / "sweep.yaml", tmp_path / "out"
    spec.write_text(LONGER.replace("grace_evals: 100", "grace_evals: 10"))
    cmd = [sys.executable, "-m", "forestsim.cli", "sweep", str(spec), "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    evals: list[Path] = []
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        evals = [e for e in out.glob("runs/*/evals.jsonl") if e.read_text().count("\n") >= 2]
        if evals:
            break
        time.sleep(0.5)
    assert evals, "no trial evaluated in time"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "--resume" in err
    before = evals[0].read_text().splitlines()
    assert 2 <= len(before) < 8  # 2048 / 256 evaluations when complete
    again = subprocess.run([*cmd, "--resume"], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    after = evals[0].read_text().splitlines()
    summary = (out / "summary.csv").read_text()
    assert after[:len(before)] == before, summary
    assert len(after) > len(before), (summary, again.stderr[-3000:])  # continued, not redone
    steps = [json.loads(line)["timesteps"] for line in after]
    assert steps == sorted(steps) and steps[-1] >= 2048
    with open(out / "summary.csv") as f:
        assert [r["status"] for r in csv.DictReader(f)] == ["finished"]


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'flightd[cluster]')")
    from forestsim.cluster import connect

    connect(None, num_cpus=2)
    # the test's own shard wrapper travels by value: the workers cannot import this file
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def serial():
    from forestsim.evaluate import evaluate
    from forestsim.runs import load_policy, world_for

    world = world_for(str(POLICY))
    return world, evaluate(load_policy(POLICY), world, episodes=40, seed=3)


def test_a_local_ray_is_loopback_only(ray_local):
    nodes = ray_local.nodes()
    assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
    assert ray_local.cluster_resources()["CPU"] == 2


def test_40_forests_on_2_workers_equal_the_serial_evaluation(ray_local, serial):
    from forestsim.cluster.shards import evaluate_sharded

    world, expected = serial
    timings: list[dict] = []
    got = evaluate_sharded(POLICY, world, episodes=40, seed=3, shard=7, progress=False,
                           timings=timings)
    assert json.dumps(got) == json.dumps(expected)
    assert sorted((t["first"], t["stop"]) for t in timings) == [
        (0, 7), (7, 14), (14, 21), (21, 28), (28, 35), (35, 40)]


def _dies_once(marker, blob, world, seed, first, stop, batch):
    """The real shard, except that the worker flying forests 10… dies the first time."""
    from forestsim.cluster.shards import fly_shard

    if first == 10 and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os._exit(1)
    return fly_shard(blob, world, seed, first, stop, batch)


def test_a_dead_worker_loses_only_its_shard_which_is_retried(ray_local, serial, tmp_path):
    import functools

    from forestsim.cluster.shards import evaluate_sharded

    world, expected = serial
    marker = tmp_path / "died"
    got = evaluate_sharded(POLICY, world, episodes=40, seed=3, shard=10, progress=False,
                           task=functools.partial(_dies_once, str(marker)))
    assert marker.exists()  # a worker did die mid-evaluation
    assert json.dumps(got) == json.dumps(expected)

    with pytest.raises(ray_local.exceptions.WorkerCrashedError):
        marker.unlink()  # with no retries the death is the evaluation's failure
        evaluate_sharded(POLICY, world, episodes=20, seed=3, shard=10, progress=False,
                         max_retries=0, task=functools.partial(_dies_once, str(marker)))


TINY = """\
set: [total_timesteps=256, n_envs=4, n_steps=64, batch_size=64, n_epochs=1, eval_every=256,
      eval_episodes=2, checkpoint_every=256, progress_bar=false, world.task.max_time_s=3]
grid:
  log_std_schedule: [[-0.5, -0.5], [-0.5, -1.5]]
asha: {grace_evals: 2}    # no rung inside this budget: each trial reaches its held-out evaluation
held_out_episodes: 3
"""


def test_a_two_trial_sweep_writes_its_ranked_table(ray_local, tmp_path):
    from forestsim.cluster.sweep import run_sweep

    spec = tmp_path / "tiny.yaml"
    spec.write_text(TINY)
    out = tmp_path / "sweep"
    rows = run_sweep(spec, out)
    with open(out / "summary.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["rank"] for r in table] == ["1", "2"]
    assert sorted(r["log_std_schedule"] for r in table) == ["[-0.5, -0.5]", "[-0.5, -1.5]"]
    assert {r["status"] for r in table} == {"finished"}
    assert all(r["held_out_episodes"] == "3" for r in table)
    rates = [float(r["held_out_rate"]) for r in table]
    assert rates == sorted(rates, reverse=True)
    assert (out / "summary.png").stat().st_size > 1000
    for r in rows:
        run = Path(r["run_dir"])
        assert run.parent == out / "runs"
        # exactly what forestsim train writes
        assert sorted(p.name for p in run.iterdir()) == [
            "best.json", "best.zip", "checkpoints", "config.yaml", "evals.jsonl",
            "latest.zip", "learning_curve.png", "vecnormalize.pkl"]
    # a finished sweep resumes to the same table without training again
    again = run_sweep(spec, out, resume=True)
    assert [r["run_dir"] for r in again] == [r["run_dir"] for r in rows]
    with pytest.raises(ValueError, match="already holds a sweep"):
        run_sweep(spec, out)


def test_without_ray_the_flag_is_one_line_naming_the_extra():
    code = ("import sys; sys.modules['ray'] = None\n"
            "from forestsim.cli import main\n"
            f"sys.exit(main(['evaluate', {str(POLICY)!r}, '--episodes', '1', '--ray']))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("forestsim:")]
    assert len(lines) == 1 and "pip install 'flightd[cluster]'" in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_a_bad_sweep_key_is_refused_before_ray_starts(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'flightd[cluster]')")
    from forestsim.cluster.sweep import run_sweep

    spec = tmp_path / "bad.yaml"
    spec.write_text("grid:\n  no_such_key: [1, 2]\n")
    with pytest.raises(ValueError, match="no_such_key"):
        run_sweep(spec, tmp_path / "out")
    # an ASHA grace period longer than the run: refused, not Tune's assertion
    spec.write_text(LONGER)
    with pytest.raises(ValueError, match=r"asha\.grace_evals must be 1 to 10 .* not 100"):
        run_sweep(spec, tmp_path / "out")


def test_a_sweep_file_becomes_a_grid_and_random_search_over_set_keys(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'flightd[cluster]')")
    from ray.tune.search.sample import Float

    from forestsim.cluster.sweep import SweepSpec, run_name, search_space

    spec = tmp_path / "s.yaml"
    spec.write_text("grid:\n  world.task.goal_x_m: [30, 48]\n"
                    "random:\n  learning_rate: {loguniform: [1.0e-4, 1.0e-3]}\nseeds: [1, 2, 3]\n")
    s = SweepSpec.load(spec)
    space = search_space(s, s.base())
    assert space["world.task.goal_x_m"] == {"grid_search": [30, 48]}
    assert space["seed"] == {"grid_search": [1, 2, 3]}
    assert isinstance(space["learning_rate"], Float)
    assert space["_base"]["total_timesteps"] == 2_000_000  # configs/ppo.yaml's
    name = run_name({"world.task.goal_x_m": 48, "seed": 2, "_base": {}}, "abc_00001")
    assert name == "goal_x_m=48_seed=2_abc_00001"

    spec.write_text("random:\n  learning_rate: {normal: [0, 1]}\n")
    with pytest.raises(ValueError, match=r"random\.learning_rate must be one of"):
        SweepSpec.load(spec)
    spec.write_text("grid:\n  ent_coef: [0.0, {a: 1}]\n")
    with pytest.raises(ValueError, match="ent_coef"):
        SweepSpec.load(spec).base()
