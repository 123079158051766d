"""``forestsim``'s command line as a user meets it: bad input is one line with exit status 2,
Ctrl-C keeps the work done so far (exit 130), and a closed pipe ends it quietly."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import onnx
import pytest
from onnx import TensorProto, helper

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "policies" / "forest_v2.onnx"
TINY = ["total_timesteps=10000000", "n_envs=2", "n_steps=16", "batch_size=32", "n_epochs=1",
        "eval_every=1000000000", "checkpoint_every=1000000000", "eval_episodes=2",
        "progress_bar=false", "world.task.goal_x_m=6", "world.task.max_time_s=10"]


def forestsim(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "forestsim.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def one_error_line(out) -> str:
    # the one-time compile notice of a cold numba cache is not part of the error
    lines = [ln for ln in out.stderr.strip().splitlines()
             if not ln.startswith("forestsim: compiling the simulator")]
    assert out.returncode == 2, out.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("forestsim: error: "), out.stderr[-2000:]
    return lines[0]


def sets(items):
    return [a for s in items for a in ("--set", s)]


def test_unknown_world_key_is_refused_at_once_by_name(tmp_path):
    run = tmp_path / "run"
    line = one_error_line(forestsim("train", "--run-dir", str(run), "--set", "world.nonsense=1"))
    assert "nonsense" in line and "sensor" in line and "task" in line  # the known keys
    assert not run.exists()


def test_a_badly_typed_value_is_one_line_and_leaves_no_run_folder(tmp_path):
    run = tmp_path / "run"
    line = one_error_line(forestsim("train", "--run-dir", str(run),
                                    "--set", "total_timesteps=abc"))
    assert "total_timesteps" in line and "int" in line
    assert not run.exists()


def test_a_bad_network_setting_is_one_line_and_leaves_no_run_folder(tmp_path):
    run = tmp_path / "run"
    line = one_error_line(forestsim("train", "--run-dir", str(run), *sets(TINY),
                                    "--set", "features=rnn"))
    assert "features" in line and "'rnn'" in line
    assert not run.exists()


def test_a_run_dir_that_holds_a_run_is_refused_unless_resumed(tmp_path):
    (tmp_path / "config.yaml").write_text("train: {}\n")
    line = one_error_line(forestsim("train", "--run-dir", str(tmp_path), *sets(TINY)))
    assert str(tmp_path) in line and "--resume" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.yaml"]


def test_a_random_onnx_file_is_one_line(tmp_path):
    bad = tmp_path / "random.onnx"
    bad.write_bytes(bytes(range(256)) * 8)
    line = one_error_line(forestsim("evaluate", str(bad), "--episodes", "1"))
    assert "random.onnx" in line and "ONNX" in line


def test_an_onnx_without_the_policy_contract_is_one_line(tmp_path):
    graph = helper.make_graph(
        [helper.make_node("Identity", ["obs"], ["act"])], "g",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [None, 2])],
        [helper.make_tensor_value_info("act", TensorProto.FLOAT, [None, 2])])
    path = tmp_path / "plain.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    line = one_error_line(forestsim("evaluate", str(path), "--episodes", "1"))
    assert "plain.onnx" in line and "contract" in line


def test_a_wrong_size_onnx_is_one_line(tmp_path):
    model = onnx.load(POLICY)
    for p in model.metadata_props:
        if p.key == "flightd.n_beams":
            p.value = "180"
    path = tmp_path / "wrong_size.onnx"
    onnx.save(model, path)
    line = one_error_line(forestsim("evaluate", str(path), "--episodes", "1"))
    assert "wrong_size.onnx" in line and "180" in line


def test_without_the_sim_extra_says_which_extra_to_install():
    hide = ("torch", "stable_baselines3", "gymnasium", "numba")
    code = (
        "import sys, importlib.abc\n"
        "class Hide(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] in {hide!r}:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Hide())\n"
        "from forestsim.cli import main\n"
        f"sys.exit(main(['evaluate', {str(POLICY)!r}, '--episodes', '1']))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    line = one_error_line(out)
    assert "flightd[sim]" in line


def test_a_closed_pipe_ends_quietly():
    proc = subprocess.Popen([sys.executable, "-m", "forestsim.cli", "--help"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader has gone before the first line, like `| head -0`
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def _interrupt_after(args, ready: str, wait_s: float, timeout_s: float = 240):
    """Start ``forestsim ARGS``, send SIGINT ``wait_s`` after stderr shows ``ready``."""
    proc = subprocess.Popen([sys.executable, "-m", "forestsim.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line)
        if ready in line:
            time.sleep(wait_s)
            proc.send_signal(signal.SIGINT)
            break
    out, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, out, "".join(seen) + err


@pytest.mark.slow
def test_ctrl_c_in_evaluate_prints_the_episodes_flown_so_far():
    assert forestsim("evaluate", str(POLICY), "--episodes", "1").returncode == 0  # compiled
    rc, out, err = _interrupt_after(["evaluate", str(POLICY), "--episodes", "100000",
                                     "--batch", "4", "--json"], "evaluating", 12.0)
    assert rc == 130, err[-2000:]
    res = json.loads(out.strip().splitlines()[-1])
    assert 0 < res["episodes"] < 100000
    assert res["success"] + res["collision"] + res["out_of_bounds"] + res["timeout"] \
        == res["episodes"]
    assert f"interrupted: {res['episodes']} of 100000 episodes" in err
    assert "Traceback" not in err


@pytest.mark.slow
def test_ctrl_c_in_train_saves_latest_zip_and_resume_continues(tmp_path):
    run = tmp_path / "run"
    rc, _, err = _interrupt_after(["train", "--run-dir", str(run), *sets(TINY)],
                                  "Ctrl-C saves latest.zip", 3.0)
    assert rc == 130, err[-2000:]
    assert (run / "latest.zip").exists() and "Traceback" not in err
    assert f"--resume {run}" in err
    out = forestsim("train", "--resume", str(run), "--set", "total_timesteps=1")
    assert out.returncode == 0, out.stderr[-2000:]
    assert (run / "best.zip").exists()
    line = one_error_line(forestsim("train", "--run-dir", str(run), *sets(TINY)))
    assert "already holds a run" in line


@pytest.mark.slow
def test_a_cold_compile_cache_is_announced_once(tmp_path):
    from forestsim.sim.compiled import COMPILE_NOTICE

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    args = [sys.executable, "-m", "forestsim.cli", "evaluate", str(POLICY), "--episodes", "1"]
    first = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert first.returncode == 0, first.stderr[-2000:]
    assert COMPILE_NOTICE in first.stderr
    again = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert again.returncode == 0 and COMPILE_NOTICE not in again.stderr, again.stderr[-2000:]
    assert first.stdout == again.stdout


def test_evaluate_baseline_is_the_exported_files_evaluation(tmp_path):
    direct = forestsim("evaluate", "--baseline", "shield", "--episodes", "20", "--json")
    assert direct.returncode == 0, direct.stderr[-2000:]
    out = tmp_path / "shield.onnx"
    exported = forestsim("export", "--baseline", "shield", "--out", str(out))
    assert exported.returncode == 0 and out.exists(), exported.stderr[-2000:]
    via_file = forestsim("evaluate", str(out), "--episodes", "20", "--json")
    assert via_file.returncode == 0, via_file.stderr[-2000:]
    res = json.loads(direct.stdout)
    assert res["episodes"] == 20 and res["success_rate_48m"] < res["success_rate"]
    assert direct.stdout == via_file.stdout


def test_a_wrong_baseline_is_argparses_exit_2():
    for cmd in (["evaluate"], ["export", "--out", "x.onnx"]):
        r = forestsim(*cmd, "--baseline", "hover")
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
        assert "--baseline: invalid choice: 'hover'" in r.stderr.strip().splitlines()[-1]
    assert not (ROOT / "x.onnx").exists()


def test_a_baseline_with_a_policy_is_one_line(tmp_path):
    line = one_error_line(forestsim("evaluate", str(POLICY), "--baseline", "forward"))
    assert "--baseline forward flies a reference pilot: give no POLICY" in line
    line = one_error_line(forestsim("export", "--baseline", "shield", "--out",
                                    str(tmp_path / "s.onnx"), "--shield"))
    assert "takes no checkpoint and no shield option" in line
    line = one_error_line(forestsim("evaluate", "--baseline", "shield", "--reference",
                                    str(tmp_path / "none.onnx")))
    assert "reference policy not found" in line
