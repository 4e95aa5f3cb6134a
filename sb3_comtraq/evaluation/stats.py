"""Statistics of evaluated episodes: means, 95 % t intervals and paired differences against
``periodic`` on the same seeds."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["EPISODE_COLUMNS", "METRIC_COLUMNS", "REFERENCE_POLICY", "mean_ci", "summarize"]

#: Columns of ``episodes.csv``, in order.
METRIC_COLUMNS = [
    "waypoints_followed",
    "waypoints_total",
    "mae",
    "goal_reached",
    "localizations_used",
    "budget",
    "mpc_failures",
    "steps",
]
EPISODE_COLUMNS = ["policy", "scenario", "noise", "seed", *METRIC_COLUMNS]
#: Paired differences are taken against this policy.
REFERENCE_POLICY = "periodic"


def mean_ci(values: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the 95% t confidence interval (NaN half-width for n < 2)."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    if n == 0:
        return float("nan"), float("nan")
    mean = float(values.mean())
    if n < 2:
        return mean, float("nan")
    from scipy import stats

    sem = float(values.std(ddof=1)) / math.sqrt(n)
    return mean, float(stats.t.ppf(0.975, n - 1) * sem)


def summarize(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per (policy, scenario, noise): ``n``, mean and 95% CI half-width (``*_mean``,
    ``*_ci95``; Student t) of ``waypoints_followed``, ``waypoints_followed_pct`` (% of
    ``waypoints_total``), ``mae`` [m], ``goal_reached_pct`` and ``localizations_used``; and the
    paired difference (policy minus ``periodic``, same seeds) of ``mae`` and
    ``waypoints_followed`` (``*_diff_mean``, ``*_diff_ci95``, ``n_paired``), NaN where
    ``periodic`` is absent.

    :param episodes: rows as returned by :func:`evaluate` (or read from ``episodes.csv``)
    """
    missing = sorted(set(EPISODE_COLUMNS) - {"steps"} - set(episodes.columns))
    if missing:
        raise ValueError(f"episodes lack column(s) {missing}; pass the DataFrame from evaluate() or episodes.csv")
    df = episodes.copy()
    df["waypoints_followed_pct"] = 100.0 * df["waypoints_followed"] / df["waypoints_total"]
    df["goal_reached_pct"] = 100.0 * df["goal_reached"].astype(float)
    keys = ["policy", "scenario", "noise"]
    out = []
    for (policy, scen, noise), group in df.groupby(keys, sort=False):
        row: dict[str, Any] = {
            "policy": policy,
            "scenario": scen,
            "noise": noise,
            "n": len(group),
            "budget": int(group["budget"].max()),
            "waypoints_total": int(group["waypoints_total"].max()),
        }
        for col in ("waypoints_followed", "waypoints_followed_pct", "mae", "goal_reached_pct", "localizations_used"):
            row[f"{col}_mean"], row[f"{col}_ci95"] = mean_ci(group[col].to_numpy())
        ref = df[(df["policy"] == REFERENCE_POLICY) & (df["scenario"] == scen) & (df["noise"] == noise)]
        paired = group.merge(ref, on="seed", suffixes=("", "_ref"))
        row["n_paired"] = len(paired)
        for col in ("mae", "waypoints_followed"):
            diff = (paired[col] - paired[f"{col}_ref"]).to_numpy(dtype=float)
            row[f"{col}_diff_mean"], row[f"{col}_diff_ci95"] = (
                mean_ci(diff) if len(diff) else (float("nan"), float("nan"))
            )
        out.append(row)
    return pd.DataFrame(out)
