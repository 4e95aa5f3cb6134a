"""Evaluation protocol of the paper's Table I: every policy on every task and noise preset over many
seeds, with common random numbers, 95% confidence intervals and paired differences.

Seed ``i`` of a run is ``env.reset(seed=seed_offset + i)`` for *every* policy, so two policies
meet the same slip sequence and their results can be compared pair by pair. Episodes run in
worker processes, one environment per chunk of seeds. The ``threshold`` policy, unless given a
``threshold_m``, is first tuned per task and noise on seeds disjoint from the evaluation seeds
(:func:`tune_threshold`).

Typical use::

    episodes = evaluate(["passive", "periodic", "threshold", "oracle"],
                        {"scenario1": scenario("scenario1")}, ["paper", "turning"], n_seeds=100)
    write_results(episodes, "results/")   # episodes.csv, summary.csv, summary.md

Workers are started with ``spawn`` (safe with torch and BLAS threads), so a script that calls
:func:`evaluate` with ``n_workers > 1`` needs the usual ``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd

from sb3_comtraq.noise import get_noise
from sb3_comtraq.policies import SchedulerPolicy, ThresholdPolicy, make_policy
from sb3_comtraq.tasks import Task

__all__ = [
    "EPISODE_COLUMNS",
    "TUNING_SEED_BASE",
    "ThresholdTuning",
    "evaluate",
    "make_env",
    "rollout",
    "summarize",
    "summary_markdown",
    "tune_threshold",
    "write_results",
]

#: Columns of ``episodes.csv``, in order.
METRIC_COLUMNS = ["waypoints_followed", "waypoints_total", "mae", "goal_reached", "localizations_used", "budget", "mpc_failures", "steps"]
EPISODE_COLUMNS = ["policy", "scenario", "noise", "seed", *METRIC_COLUMNS]
#: Threshold tuning uses seeds ``TUNING_SEED_BASE + i``; evaluation seeds must stay below it.
TUNING_SEED_BASE = 1_000_000_000
#: Paired differences are taken against this policy.
REFERENCE_POLICY = "periodic"
_SEEDS_PER_CHUNK = 10


# ---------------------------------------------------------------------------------- episodes
def make_env(policy: SchedulerPolicy, task: Task, noise: str, env_config: dict[str, Any] | None = None) -> gym.Env:
    """The environment ``policy`` acts in, on the task it is evaluated on (see
    :meth:`SchedulerPolicy.prepare_task`)."""
    env_config = dict(env_config or {})
    return gym.make(policy.env_id, task=policy.prepare_task(task, env_config), noise=noise, disable_env_checker=True, **env_config)


def rollout(policy: SchedulerPolicy, env: gym.Env, seed: int) -> dict[str, Any]:
    """Run one episode: ``env.reset(seed=seed)``, ``policy.reset(env)``, then greedy actions.

    :param policy: the scheduler (or full-control policy for ``ComTraQFull-v0``)
    :param env: an environment of ``policy.env_id``
    :param seed: the episode seed (common random numbers)
    :return: ``metrics`` (the episode metrics dict), ``history`` (``env.history()``),
        ``observations`` (T, obs_dim) at each decision, ``actions`` (T,), ``return``
    """
    obs, _ = env.reset(seed=int(seed))
    policy.reset(env.unwrapped, seed=int(seed))
    observations, actions, total = [], [], 0.0
    while True:
        action, _ = policy.predict(obs, deterministic=True)
        observations.append(obs)
        actions.append(int(action))
        obs, reward, terminated, truncated, info = env.step(int(action))
        total += float(reward)
        if terminated or truncated:
            break
    return {
        "metrics": info["episode_metrics"],
        "history": env.unwrapped.history(),
        "observations": np.asarray(observations, dtype=np.float32),
        "actions": np.asarray(actions, dtype=np.int64),
        "return": total,
    }


# --------------------------------------------------------------------------- threshold tuning
@dataclass
class ThresholdTuning:
    """Result of :func:`tune_threshold`.

    :param threshold_m: the tuned trigger level [m]
    :param used_frac: mean fraction of the budget it spent on the tuning seeds
    :param evaluations: every ``(threshold_m, used_frac)`` tried, in order
    """

    threshold_m: float
    used_frac: float
    evaluations: list[tuple[float, float]] = field(default_factory=list)


def tune_threshold(task: Task, noise: str, env_config: dict[str, Any] | None = None, n_seeds: int = 6,
                   target_frac: float = 0.9, grid_factor: float = 1.5, seed_base: int = TUNING_SEED_BASE) -> ThresholdTuning:
    """Tune the ``threshold`` policy's trigger so that it spends the budget, as late as it can.

    Candidates form a geometric grid (ratio ``grid_factor``) from the largest belief spread a
    never-localizing run reaches on the tuning seeds (nothing would be spent) down to a
    thousandth of it (the budget goes in the first steps). They are tried from the top down and
    the first, i.e. the *highest*, threshold whose mean spend on the tuning seeds reaches
    ``target_frac`` of the budget wins. The spend is not monotone in the threshold (a belief
    that drifts makes the MPC steer hard, which raises the slip and the spread), so a grid scan
    is used rather than bisection.

    :param task: the task (trajectory and budget)
    :param noise: slip preset name
    :param env_config: environment config, as in the evaluation
    :param n_seeds: tuning episodes per candidate threshold
    :param target_frac: required mean fraction of the budget spent
    :param grid_factor: ratio between neighbouring candidates (> 1)
    :param seed_base: tuning seeds are ``seed_base + i``, disjoint from the evaluation seeds
    """
    if not 0 < target_frac <= 1:
        raise ValueError(f"target_frac must be in (0, 1], got {target_frac!r}")
    if not grid_factor > 1:
        raise ValueError(f"grid_factor must be > 1, got {grid_factor!r}")
    if task.budget == 0:
        return ThresholdTuning(0.0, float("nan"))
    seeds = [seed_base + i for i in range(max(1, int(n_seeds)))]
    policy = ThresholdPolicy(0.0)
    env = make_env(policy, task, noise, env_config)
    passive = make_policy("passive")
    top_m = max(float(rollout(passive, env, s)["history"]["belief_spread_m"].max()) for s in seeds)
    top_m = max(top_m, 1e-3)
    n_grid = int(math.ceil(math.log(1e3) / math.log(grid_factor))) + 1
    evaluations: list[tuple[float, float]] = []
    for i in range(1, n_grid + 1):
        policy.threshold_m = top_m / grid_factor**i
        frac = float(np.mean([rollout(policy, env, s)["metrics"]["localizations_used"] for s in seeds])) / task.budget
        evaluations.append((policy.threshold_m, frac))
        if frac >= target_frac:
            break
    env.close()
    # none reached the target (a budget the episode cannot use): the one that spent the most
    best = evaluations[-1] if evaluations[-1][1] >= target_frac else max(evaluations, key=lambda e: e[1])
    return ThresholdTuning(best[0], best[1], evaluations)


# ------------------------------------------------------------------------------- the protocol
@dataclass(frozen=True)
class _Chunk:
    policy: str
    policy_kwargs: dict[str, Any]
    task: Task
    scenario: str
    noise: str
    env_config: dict[str, Any]
    seeds: tuple[int, ...]


def _init_worker() -> None:
    """One thread per worker: for torch (imported later, when a model policy loads) and BLAS."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    global _IN_WORKER
    _IN_WORKER = True


_IN_WORKER = False


def _limit_torch_threads() -> None:
    if _IN_WORKER and "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_chunk(chunk: _Chunk) -> list[dict[str, Any]]:
    """Worker: build the policy and its env once, run every seed of the chunk."""
    policy = make_policy(chunk.policy, **chunk.policy_kwargs)
    _limit_torch_threads()
    env = make_env(policy, chunk.task, chunk.noise, chunk.env_config)
    rows = []
    for seed in chunk.seeds:
        metrics = rollout(policy, env, seed)["metrics"]
        rows.append({"policy": chunk.policy, "scenario": chunk.scenario, "noise": chunk.noise, "seed": seed,
                     **{k: metrics[k] for k in METRIC_COLUMNS}})
    env.close()
    return rows


def _run_tuning(task: Task, noise: str, env_config: dict[str, Any]) -> ThresholdTuning:
    return tune_threshold(task, noise, env_config)


class _InlineExecutor:
    """``submit`` runs at once in this process (``n_workers <= 1``)."""

    def submit(self, fn, *args) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # re-raised by future.result()
            future.set_exception(exc)
        return future

    def __enter__(self) -> _InlineExecutor:
        return self

    def __exit__(self, *exc: Any) -> None:
        return None


def _validate(policies: list[str], tasks: dict[str, Task], noises: list[str], policy_kwargs: dict[str, dict[str, Any]],
              n_seeds: int, seed_offset: int) -> None:
    if not policies or not tasks or not noises:
        raise ValueError("evaluate needs at least one policy, one task and one noise preset")
    for name in policies:
        make_policy(name, **policy_kwargs.get(name, {}))  # unknown names, bad kwargs, missing models fail here
    for noise in noises:
        get_noise(noise)
    for name, task in tasks.items():
        if not isinstance(task, Task):
            raise TypeError(f"tasks[{name!r}] must be a Task (sb3_comtraq.scenario(...) or Task(load_trajectory(...), budget))")
    if n_seeds < 1 or seed_offset < 0:
        raise ValueError(f"n_seeds must be >= 1 and seed_offset >= 0, got {n_seeds}, {seed_offset}")
    if seed_offset + n_seeds > TUNING_SEED_BASE:
        raise ValueError(f"evaluation seeds must stay below {TUNING_SEED_BASE} (threshold tuning seeds)")


def evaluate(policies: list[str], tasks: dict[str, Task], noises: list[str], n_seeds: int = 100, n_workers: int = 2,
             seed_offset: int = 0, env_config: dict[str, Any] | None = None,
             policy_kwargs: dict[str, dict[str, Any]] | None = None, progress: bool = True) -> pd.DataFrame:
    """Run every policy on every task and noise preset for ``n_seeds`` seeds.

    :param policies: registered policy names (:data:`sb3_comtraq.policies.POLICIES`)
    :param tasks: scenario label -> task
    :param noises: slip preset names
    :param n_seeds: episodes per (policy, scenario, noise)
    :param n_workers: worker processes (``<= 1``: run in this process)
    :param seed_offset: episode ``i`` uses ``env.reset(seed=seed_offset + i)``
    :param env_config: environment config keys (e.g. ``n_particles``) for every env
    :param policy_kwargs: policy name -> constructor kwargs (e.g. ``{"comtraq": {"model_path": p}}``,
        ``{"threshold": {"threshold_m": 0.2}}`` to skip tuning)
    :param progress: show a tqdm progress bar
    :return: one row per (policy, scenario, noise, seed), columns :data:`EPISODE_COLUMNS`; the
        tuned thresholds are in ``.attrs["threshold_m"]`` (``"scenario/noise" -> metres``)
    """
    from tqdm.auto import tqdm

    policies, noises = list(dict.fromkeys(policies)), list(dict.fromkeys(noises))
    env_config = dict(env_config or {})
    policy_kwargs = {k: dict(v) for k, v in (policy_kwargs or {}).items()}
    _validate(policies, tasks, noises, policy_kwargs, n_seeds, seed_offset)
    seeds = [seed_offset + i for i in range(n_seeds)]
    size = max(1, min(_SEEDS_PER_CHUNK, math.ceil(n_seeds / max(n_workers, 1))))
    seed_chunks = [tuple(seeds[i : i + size]) for i in range(0, n_seeds, size)]

    def chunks_for(name: str, label: str, noise: str, kwargs: dict[str, Any]) -> list[_Chunk]:
        return [_Chunk(name, kwargs, tasks[label], label, noise, env_config, c) for c in seed_chunks]

    tune = "threshold" in policies and policy_kwargs.get("threshold", {}).get("threshold_m") is None
    executor = (ProcessPoolExecutor(n_workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker)
                if n_workers > 1 else _InlineExecutor())
    rows: list[dict[str, Any]] = []
    thresholds: dict[str, float] = {}
    bar = tqdm(total=len(policies) * len(tasks) * len(noises) * n_seeds, desc="evaluate", unit="episode", disable=not progress)
    with executor as pool, bar:
        pending: dict[Future, Any] = {}
        for label in tasks:
            for noise in noises:
                if tune:
                    pending[pool.submit(_run_tuning, tasks[label], noise, env_config)] = ("tune", label, noise)
                for name in policies:
                    if name == "threshold" and tune:
                        continue
                    for chunk in chunks_for(name, label, noise, policy_kwargs.get(name, {})):
                        pending[pool.submit(_run_chunk, chunk)] = ("run", len(chunk.seeds))
        try:
            while pending:
                done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                for future in done:
                    what = pending.pop(future)
                    if what[0] == "run":
                        rows.extend(future.result())
                        bar.update(what[1])
                        continue
                    _, label, noise = what
                    tuning = future.result()
                    thresholds[f"{label}/{noise}"] = tuning.threshold_m
                    bar.set_postfix_str(f"threshold {label}/{noise} = {tuning.threshold_m:.3f} m")
                    kwargs = {**policy_kwargs.get("threshold", {}), "threshold_m": tuning.threshold_m}
                    for chunk in chunks_for("threshold", label, noise, kwargs):
                        pending[pool.submit(_run_chunk, chunk)] = ("run", len(chunk.seeds))
        except BaseException:  # a failed chunk or Ctrl-C: drop the queued work instead of finishing it
            for future in pending:
                future.cancel()
            raise
    episodes = _sorted_frame(rows, {"policy": policies, "scenario": list(tasks), "noise": noises})
    episodes.attrs["threshold_m"] = thresholds
    return episodes


def _sorted_frame(rows: list[dict[str, Any]], order: dict[str, list[str]]) -> pd.DataFrame:
    """Episode rows in the order the caller listed policies, scenarios and noises, then by seed."""
    episodes = pd.DataFrame(rows, columns=EPISODE_COLUMNS)
    for col, cats in order.items():
        episodes[col] = pd.Categorical(episodes[col], categories=cats, ordered=True)
    episodes = episodes.sort_values([*order, "seed"]).reset_index(drop=True)
    for col in order:
        episodes[col] = episodes[col].astype(str)
    episodes["goal_reached"] = episodes["goal_reached"].astype(bool)
    return episodes


# ---------------------------------------------------------------------------------- summaries
def _mean_ci(values: np.ndarray) -> tuple[float, float]:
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
        row: dict[str, Any] = {"policy": policy, "scenario": scen, "noise": noise, "n": len(group),
                               "budget": int(group["budget"].max()), "waypoints_total": int(group["waypoints_total"].max())}
        for col in ("waypoints_followed", "waypoints_followed_pct", "mae", "goal_reached_pct", "localizations_used"):
            row[f"{col}_mean"], row[f"{col}_ci95"] = _mean_ci(group[col].to_numpy())
        ref = df[(df["policy"] == REFERENCE_POLICY) & (df["scenario"] == scen) & (df["noise"] == noise)]
        paired = group.merge(ref, on="seed", suffixes=("", "_ref"))
        row["n_paired"] = len(paired)
        for col in ("mae", "waypoints_followed"):
            diff = (paired[col] - paired[f"{col}_ref"]).to_numpy(dtype=float)
            row[f"{col}_diff_mean"], row[f"{col}_diff_ci95"] = _mean_ci(diff) if len(diff) else (float("nan"), float("nan"))
        out.append(row)
    return pd.DataFrame(out)


def _fmt(mean: float, ci: float, digits: int) -> str:
    if not np.isfinite(mean):
        return "n/a"
    return f"{mean:.{digits}f}" + (f" ± {ci:.{digits}f}" if np.isfinite(ci) else "")


def summary_markdown(summary: pd.DataFrame) -> str:
    """The paper's Table I, one table per noise preset: rows are policies, each scenario has
    waypoints followed, MAE, goal reached, updates used and the paired MAE difference against
    ``periodic`` (mean ± 95% CI half-width)."""
    parts = ["# Results", "", "Mean ± 95% confidence half-width (Student t) over seeds; Δ MAE is the paired "
             f"difference against `{REFERENCE_POLICY}` on the same seeds (negative = better). `oracle` has an "
             "unlimited budget (one update per step): the upper bound.", ""]
    for noise, by_noise in summary.groupby("noise", sort=False):
        table = pd.DataFrame({"policy": list(dict.fromkeys(by_noise["policy"]))})
        for scen, s in by_noise.groupby("scenario", sort=False):
            s = s.set_index("policy").reindex(table["policy"])
            total, budget = int(s["waypoints_total"].max()), int(s["budget"].min())
            table[f"{scen}: waypoints (of {total})"] = [_fmt(m, c, 1) for m, c in zip(s["waypoints_followed_mean"], s["waypoints_followed_ci95"])]
            table[f"{scen}: MAE [m]"] = [_fmt(m, c, 3) for m, c in zip(s["mae_mean"], s["mae_ci95"])]
            table[f"{scen}: goal [%]"] = [_fmt(m, c, 0) for m, c in zip(s["goal_reached_pct_mean"], s["goal_reached_pct_ci95"])]
            table[f"{scen}: updates (B={budget})"] = [_fmt(m, c, 1) for m, c in zip(s["localizations_used_mean"], s["localizations_used_ci95"])]
            table[f"{scen}: Δ MAE [m]"] = [_fmt(m, c, 3) for m, c in zip(s["mae_diff_mean"], s["mae_diff_ci95"])]
        n = int(by_noise["n"].max())
        parts += [f"## noise: {noise} ({n} seeds)", "", table.to_markdown(index=False), ""]
    return "\n".join(parts)


def write_results(episodes: pd.DataFrame, out_dir: str | Path) -> list[Path]:
    """Write ``episodes.csv``, ``summary.csv``, ``summary.md`` (and ``thresholds.csv`` when
    the threshold policy was tuned) into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(episodes)
    paths = [out / "episodes.csv", out / "summary.csv", out / "summary.md"]
    episodes.to_csv(paths[0], index=False)
    summary.to_csv(paths[1], index=False)
    paths[2].write_text(summary_markdown(summary) + "\n", encoding="utf-8")
    thresholds = episodes.attrs.get("threshold_m") or {}
    if thresholds:
        paths.append(out / "thresholds.csv")
        pd.DataFrame([{"scenario": k.rsplit("/", 1)[0], "noise": k.rsplit("/", 1)[1], "threshold_m": v} for k, v in thresholds.items()]).to_csv(paths[-1], index=False)
    return paths
