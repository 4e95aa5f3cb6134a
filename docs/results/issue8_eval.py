"""Issue 8 evaluation: a scheduler model against ``periodic`` and the tuned ``threshold`` on the
two scenarios and generated held-out paths, every preset except ``none``, paired seeds.

Usage (from the repository root)::

    .venv/bin/python docs/results/issue8_eval.py --model sb3_comtraq/pretrained/comtraq_dqn.zip \
        --seeds 300 --out logs/issue8/eval --md docs/results/issue8.md

Writes the episodes (resumable, :func:`sb3_comtraq.evaluation.evaluate`) and a Markdown table of
mean, median and 10 %-trimmed-mean paired differences of MAE with 95 % intervals (t-interval
for the mean, percentile bootstrap with 2,000 resamples for the median and the trimmed mean),
the goal rate and the fraction of waypoints followed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from sb3_comtraq.generators import generate
from sb3_comtraq.tasks import Task, budget_for, scenario

#: Held-out generated paths: trajectory seeds from 3_000_000 (training draws below 1e6,
#: validation uses 2_000_000 + i), 500-1,000 waypoints, the paper's budget ratio.
HELD_OUT_SEED_BASE = 3_000_000


def held_out_tasks(n_tasks: int) -> dict[str, Task]:
    """``n_tasks`` generated paths that training and selection never used."""
    tasks = {}
    for i in range(n_tasks):
        n = 500 + (500 * i) // max(n_tasks - 1, 1)
        traj = generate("smooth", n, seed=HELD_OUT_SEED_BASE + i)
        tasks[f"heldout{i}-{n}"] = Task(traj, budget=budget_for(n), name=f"heldout{i}-{n}")
    return tasks


def paired(d: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
    """Mean (t-interval), median and 10 % trimmed mean (bootstrap) of paired differences."""
    n = len(d)
    half = stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / np.sqrt(n)
    boot = rng.choice(d, size=(2000, n), replace=True)
    med, trim = np.median(boot, axis=1), stats.trim_mean(boot, 0.1, axis=1)
    return {"mean": d.mean(), "mean_lo": d.mean() - half, "mean_hi": d.mean() + half,
            "median": np.median(d), "median_lo": np.percentile(med, 2.5), "median_hi": np.percentile(med, 97.5),
            "trim": stats.trim_mean(d, 0.1), "trim_lo": np.percentile(trim, 2.5), "trim_hi": np.percentile(trim, 97.5)}


def report(episodes: pd.DataFrame, learned: str = "comtraq") -> str:
    """The Markdown table of ``learned`` vs periodic and threshold per (scenario, noise)."""
    rng = np.random.default_rng(0)
    lines = ["| task | noise | periodic MAE | threshold MAE | learned MAE | vs periodic: mean [95 % CI] | median | trimmed | vs threshold: mean [95 % CI] | goal % (per / thr / learned) | waypoints % (per / learned) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (task, noise), cell in episodes.astype({"scenario": str, "noise": str}).groupby(["scenario", "noise"], sort=False):
        wide = cell.pivot(index="seed", columns="policy", values="mae").dropna()
        goal = cell.pivot(index="seed", columns="policy", values="goal_reached").loc[wide.index]
        cell = cell.assign(wp_frac=cell["waypoints_followed"] / cell["waypoints_total"])
        wp = cell.pivot(index="seed", columns="policy", values="wp_frac").loc[wide.index]
        vp = paired((wide[learned] - wide["periodic"]).to_numpy(), rng)
        vt = paired((wide[learned] - wide["threshold"]).to_numpy(), rng)
        wp_s = f"{100 * wp['periodic'].mean():.1f} / {100 * wp[learned].mean():.1f}"
        lines.append(
            f"| {task} | {noise} | {wide['periodic'].mean():.3f} | {wide['threshold'].mean():.3f} | {wide[learned].mean():.3f} "
            f"| {vp['mean']:+.3f} [{vp['mean_lo']:+.3f}, {vp['mean_hi']:+.3f}] | {vp['median']:+.3f} [{vp['median_lo']:+.3f}, {vp['median_hi']:+.3f}] "
            f"| {vp['trim']:+.3f} [{vp['trim_lo']:+.3f}, {vp['trim_hi']:+.3f}] | {vt['mean']:+.3f} [{vt['mean_lo']:+.3f}, {vt['mean_hi']:+.3f}] "
            f"| {100 * goal['periodic'].mean():.0f} / {100 * goal['threshold'].mean():.0f} / {100 * goal[learned].mean():.0f} | {wp_s} |")
    return "\n".join(lines)


def main() -> None:
    from sb3_comtraq.evaluation import evaluate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--seeds", type=int, default=300)
    ap.add_argument("--noise", default="paper,turning,terrain")
    ap.add_argument("--held-out", type=int, default=2, help="generated held-out paths (0: scenarios only)")
    ap.add_argument("--scenarios", default="scenario1,scenario2")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--md", default="")
    args = ap.parse_args()
    tasks = {s: scenario(s) for s in args.scenarios.split(",") if s}
    tasks.update(held_out_tasks(args.held_out))
    episodes = evaluate(["periodic", "threshold", "comtraq"], tasks, args.noise.split(","), n_seeds=args.seeds,
                        n_workers=args.workers, policy_kwargs={"comtraq": {"model_path": args.model}},
                        progress=False, out_dir=args.out)
    table = report(episodes)
    print(table)
    if args.md:
        Path(args.md).write_text(f"Model: `{args.model}`, {args.seeds} paired seeds.\n\n{table}\n")


if __name__ == "__main__":
    main()
