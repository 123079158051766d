"""Watching a training run: the status line (on a terminal and in a log), the learning curve,
and the same evaluations from two runs with the same seed and config."""

import io
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from forestsim.learn.curve import write_learning_curve
from forestsim.learn.progress import PLAIN_EVERY_S, RATE_WINDOW_S, TTY_EVERY_S, Progress

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# two evaluations: after 1024 decisions, and the last after the last update at 2048
TINY = ["total_timesteps=2048", "n_envs=8", "n_steps=128", "batch_size=256", "n_epochs=2",
        "eval_every=1024", "eval_episodes=8", "checkpoint_every=1000000",
        "world.task.goal_x_m=6", "world.task.max_time_s=20"]


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_log_gets_plain_lines_at_most_every_30_s_with_the_rate_of_the_last_10_s():
    clock, out = Clock(), io.StringIO()
    p = Progress(100_000, label="run", stream=out, clock=clock)
    assert not p.tty and p.every == PLAIN_EVERY_S
    # 100 decisions/s for 60 s, then 1000/s: the rate follows within the window
    n = 0
    for _ in range(600):
        clock.t += 0.1
        n += 10
        p.update(n)
    assert p.rate() == pytest.approx(100, rel=0.02)
    for _ in range(int(10 * RATE_WINDOW_S) + 10):
        clock.t += 0.1
        n += 100
        p.update(n)
    assert p.rate() == pytest.approx(1000, rel=0.06)
    p.evaluated(7_000, 0.25)
    p.evaluated(9_000, 0.125)
    p.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    # 71 s of updates: the first at once, then one each 30 s, then the final line
    assert len(lines) == 1 + 2 + 1, lines
    assert lines[0].startswith("run: 10/100,000 decisions (0.0 %) | -/s | ETA -")
    left_s = round((100_000 - n) / p.rate())
    assert 60 < left_s < 3600
    assert lines[-1] == (f"run: {n:,}/100,000 decisions ({100 * n / 100_000:.1f} %) | "
                         f"{p.rate():,.0f}/s | ETA {left_s // 60}m{left_s % 60:02d}s | "
                         "eval 12.5 % at 9,000 (best 25.0 % at 7,000)")


def test_a_terminal_line_is_rewritten_at_most_once_a_second_and_steps_aside():
    master, slave = os.openpty()
    tty = open(slave, "w")  # noqa: SIM115 - closed below, with the pty
    clock = Clock()
    try:
        p = Progress(1000, label="run", stream=tty, clock=clock)
        assert p.tty and p.every == TTY_EVERY_S
        for k in range(1, 51):  # 5 s of updates, ten a second
            clock.t += 0.1
            p.update(10 * k)
        msg = io.StringIO()
        p.message("[eval] step 500: success 0.500", file=msg)
        p.close()
        tty.flush()
        written = os.read(master, 65536).decode()
    finally:
        tty.close()
        os.close(master)
    assert msg.getvalue() == "[eval] step 500: success 0.500\n"
    draws = written.split("\r")
    # five draws in 5 s (the first at once), then the redraw below the message, which
    # stays the final line
    status = [d for d in draws if d.startswith("run: ")]
    assert len(status) == 5 + 1, draws
    assert status[-1].startswith("run: 500/1,000 decisions (50.0 %) | 100/s | ETA 5s")
    assert "\x1b[K" in draws  # the line cleared before the message
    assert "\x1b[K" in written and "\n" not in written.rstrip("\r\n")
    assert written.endswith("\n")


def test_the_curve_marks_the_best_and_reads_a_dagger_log(tmp_path):
    assert write_learning_curve(tmp_path) is None  # nothing evaluated yet
    rows = [{"round": k, "samples": 512 * (k + 1), "wall_s": 3.0 * (k + 1), "episodes": 4,
             "success_rate": s, "train_return": r}
            for k, (s, r) in enumerate([(0.25, -40.0), (0.75, 10.0), (0.5, None)])]
    (tmp_path / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "best.json").write_text(json.dumps(rows[1]))
    png = write_learning_curve(tmp_path)
    assert png == tmp_path / "learning_curve.png"
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.json", "evals.jsonl",
                                                          "learning_curve.png"]


def _train(run: Path, stderr_on_pty: bool) -> tuple[str, str]:
    """``forestsim train`` of the tiny config into ``run``; (stdout, stderr)."""
    args = [sys.executable, "-m", "forestsim.cli", "train", "--run-dir", str(run)]
    args += [a for s in TINY for a in ("--set", s)]
    if not stderr_on_pty:
        out = subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout, out.stderr
    master, slave = os.openpty()
    chunks: list[bytes] = []

    def read() -> None:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # the pty's last writer has gone
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        out = subprocess.run(args, stdout=subprocess.PIPE, stderr=slave, text=True,
                             timeout=120, cwd=ROOT)
    finally:
        os.close(slave)
    reader.join(10)
    os.close(master)
    err = b"".join(chunks).decode(errors="replace")
    assert out.returncode == 0, err[-3000:]
    return out.stdout, err


@pytest.mark.slow
def test_two_runs_with_one_seed_give_the_same_evaluations_and_each_its_curve(tmp_path):
    out_a, err_a = _train(tmp_path / "a", stderr_on_pty=True)
    out_b, err_b = _train(tmp_path / "b", stderr_on_pty=False)
    rows = []
    for run in (tmp_path / "a", tmp_path / "b"):
        evals = [json.loads(x) for x in (run / "evals.jsonl").read_text().splitlines()]
        assert [e["timesteps"] for e in evals] == [1024, 2048]
        assert all(e["wall_s"] > 0 for e in evals) and evals[-1]["train_return"] is not None
        rows.append([{k: v for k, v in e.items() if k != "wall_s"} for e in evals])
        assert (run / "learning_curve.png").read_bytes()[:8] == PNG_MAGIC
    assert rows[0] == rows[1]
    # on the terminal the status line is rewritten in place; in the log it is plain lines
    assert "\r" in err_a and "a: 2,048/2,048 decisions (100.0 %)" in err_a
    assert "\r" not in err_b
    status = [ln for ln in err_b.splitlines() if ln.startswith("b: ")]
    assert status[-1].startswith("b: 2,048/2,048 decisions (100.0 %)"), err_b
    best = max(rows[1], key=lambda e: (e["success_rate"], e["timesteps"]))
    assert status[-1].endswith(f"(best {100 * best['success_rate']:.1f} % at "
                               f"{best['timesteps']:,})")
    for out in (out_a, out_b):
        assert out.count("[eval] step") == 2 and "learning_curve.png" in out
