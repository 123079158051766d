"""A run's ``learning_curve.png``, drawn from its evaluation log ``evals.jsonl`` (one JSON
object per held-out evaluation, written by ``forestsim train`` and ``forestsim imitate``).

Top: held-out success rate and the mean return of the training episodes against decisions;
bottom: the same against the run's wall time. The evaluation whose weights are ``best.zip``
(``best.json``) is marked. matplotlib is imported only here, on its Agg canvas (no display).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

CURVE_FILE = "learning_curve.png"
EVALS_FILE = "evals.jsonl"


def decisions(row: dict) -> int:
    """The decisions a run had made at an evaluation: PPO's ``timesteps``, DAgger's
    labelled ``samples``."""
    return int(row["timesteps"] if "timesteps" in row else row["samples"])


def read_evals(run: str | Path) -> list[dict]:
    path = Path(run) / EVALS_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_learning_curve(run: str | Path) -> Path | None:
    """Draw ``RUN/learning_curve.png`` (written aside, then renamed, so a viewer never reads
    half a file); None when the run has no evaluation yet."""
    run = Path(run)
    rows = read_evals(run)
    if not rows:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    best_file = run / "best.json"
    best = json.loads(best_file.read_text()) if best_file.exists() else None
    fig = Figure(figsize=(8, 6.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 1)
    minutes = rows[-1]["wall_s"] >= 120
    x_of = {"decisions": decisions,
            f"wall time ({'min' if minutes else 's'})":
                lambda r: r["wall_s"] / (60.0 if minutes else 1.0)}
    for ax, (xlabel, x) in zip(axes, x_of.items()):
        xs = [x(r) for r in rows]
        ax.plot(xs, [100 * r["success_rate"] for r in rows], "o-", color="C0", ms=3,
                label="held-out success")
        ax.set_ylim(-3, 103)
        ax.set_ylabel("held-out success (%)", color="C0")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        if best is not None:
            ax.plot([x(best)], [100 * best["success_rate"]], "*", color="C3", ms=14,
                    label=f"best.zip ({100 * best['success_rate']:.1f} %)")
        ret = [(xi, r["train_return"]) for xi, r in zip(xs, rows)
               if r.get("train_return") is not None]
        if ret:
            ax2 = ax.twinx()
            ax2.plot(*zip(*ret), "s--", color="C1", ms=3, label="mean return (training)")
            ax2.set_ylabel("mean return, training episodes", color="C1")
            ax.set_zorder(ax2.get_zorder() + 1)  # the success curve and its star on top
            ax.patch.set_visible(False)
        handles, labels = ax.get_legend_handles_labels()
        if ret:
            more = ax2.get_legend_handles_labels()
            handles, labels = handles + more[0], labels + more[1]
    # one legend for both panels, above them, where it hides no point
    fig.legend(handles, labels, loc="upper center", ncol=3, fontsize=8,
               bbox_to_anchor=(0.5, 0.955), frameon=False)
    last = rows[-1]
    fig.suptitle(f"{run.name}: {len(rows)} evaluations of {last['episodes']} held-out forests,"
                 f" {decisions(last):,} decisions")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    out = run / CURVE_FILE
    tmp = run / ("." + CURVE_FILE + ".partial")
    fig.savefig(tmp, dpi=100, format="png")
    os.replace(tmp, out)
    return out
