"""Evaluation protocol of the paper's Table I: every policy on every task and noise preset over many
seeds, with common random numbers, 95% confidence intervals and paired differences.

Seed ``i`` of a run is ``env.reset(seed=seed_offset + i)`` for *every* policy, so two policies
meet the same slip sequence and their results can be compared pair by pair. Episodes run in
worker processes: each chunk of seeds of one (policy, task, noise) runs through one VecEnv with
one sub-env per seed (:func:`make_vec_env`, :func:`run_episodes`); seed ``s`` gives the same
episode whatever the chunking. The ``threshold`` policy, unless given a
``threshold_m``, is first tuned per task and noise on seeds disjoint from the evaluation seeds
(:func:`tune_threshold`).

Typical use::

    episodes = evaluate(["passive", "periodic", "threshold", "oracle"],
                        {"scenario1": scenario("scenario1")}, ["paper", "turning"], n_seeds=100,
                        out_dir="results/")   # manifest.json, episodes/, episodes.csv, summary.csv, summary.md

With ``out_dir`` the run is saved as it goes and the same call continues it after a kill (see
:mod:`sb3_comtraq.run_folder`); workers end with the parent (:mod:`sb3_comtraq.worker_pool`).

Workers are started with ``spawn`` (safe with torch and BLAS threads), so a script that calls
:func:`evaluate` with ``n_workers > 1`` needs the usual ``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import hashlib
import math
import sys
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
import pandas as pd
from stable_baselines3.common.vec_env import VecEnv

from sb3_comtraq import worker_pool
from sb3_comtraq.noise import get_noise
from sb3_comtraq.policies import SchedulerPolicy, ThresholdPolicy, make_policy
from sb3_comtraq.run_folder import RunFolder
from sb3_comtraq.tasks import Task
from sb3_comtraq.vec_env import make_comtraq_vec_env

if TYPE_CHECKING:
    from sb3_comtraq.envs.base import BudgetedTrackingEnv

__all__ = [
    "EPISODE_COLUMNS",
    "TUNING_SEED_BASE",
    "ThresholdTuning",
    "evaluate",
    "make_env",
    "make_vec_env",
    "rollout",
    "run_arguments",
    "run_episodes",
    "run_seeds",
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
    """The environment ``policy`` acts in, with the config it is evaluated with (see
    :meth:`SchedulerPolicy.env_config`: ``oracle`` gets ``unlimited_budget=True``)."""
    return gym.make(policy.env_id, task=task, noise=noise, disable_env_checker=True, **policy.env_config(env_config))


def make_vec_env(policy: SchedulerPolicy, task: Task, noise: str, env_config: dict[str, Any], first_seed: int,
                 n_envs: int) -> VecEnv:
    """``n_envs`` sub-environments of ``policy.env_id`` stepped together by the batched simulator
    (:func:`sb3_comtraq.make_comtraq_vec_env`), sub-env ``i`` seeded ``first_seed + i`` at its next
    reset; each gives the same episode as :func:`make_env` with that seed."""
    return make_comtraq_vec_env(n_envs, env_id=policy.env_id, seed=first_seed, task=task, noise=noise, **policy.env_config(env_config))


def run_episodes(policy: Any, venv: VecEnv, first_seed: int) -> list[dict[str, Any]]:
    """One episode per sub-env, sub-env ``i`` with seed ``first_seed + i``: the episode metrics,
    in sub-env order. Seed ``s`` gives the same episode whatever the number of sub-envs.

    :param policy: the scheduler, bound here to ``venv``, or anything with SB3's ``predict``
        (a model)
    :param venv: sub-envs of ``policy.env_id`` (see :func:`make_vec_env`)
    :param first_seed: seed of sub-env 0
    """
    return run_episodes_with_returns(policy, venv, first_seed)[0]


def run_seeds(policy: Any, task: Task, noise: str, n_seeds: int, env_config: dict[str, Any] | None = None,
              batch: int = 150) -> list[dict[str, Any]]:
    """Episode metrics of seeds ``0 .. n_seeds - 1`` of a policy object (a registered one or a
    :class:`SchedulerPolicy` subclass of your own), ``batch`` episodes per batched simulator, in
    this process. :func:`evaluate` does the same for registered policy names, in parallel,
    resumable and written to files.

    :param policy: the scheduler; its ``env_id`` and :meth:`SchedulerPolicy.env_config` pick the
        environment
    :param task: the task every episode runs
    :param noise: slip preset name
    :param n_seeds: number of episodes (seeds ``0 .. n_seeds - 1``)
    :param env_config: env config keys
    :param batch: episodes per batched simulator (memory)
    """
    if isinstance(n_seeds, bool) or not isinstance(n_seeds, (int, np.integer)) or n_seeds < 1:
        raise ValueError(f"n_seeds must be a whole number >= 1, got {n_seeds!r}")
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a whole number >= 1, got {batch!r}")
    out: list[dict[str, Any]] = []
    for first in range(0, int(n_seeds), int(batch)):
        venv = make_vec_env(policy, task, noise, dict(env_config or {}), first, min(int(batch), int(n_seeds) - first))
        try:
            out += run_episodes(policy, venv, first)
        finally:
            venv.close()
    return out


def run_episodes_with_returns(policy: Any, venv: VecEnv, first_seed: int) -> tuple[list[dict[str, Any]], list[float], list[int]]:
    """:func:`run_episodes` plus each episode's undiscounted return and length in steps."""
    n_envs = venv.num_envs
    venv.seed(first_seed)
    obs = venv.reset()
    if hasattr(policy, "bind"):
        policy.bind(venv, seeds=range(first_seed, first_seed + n_envs))
    metrics: list[dict[str, Any] | None] = [None] * n_envs
    returns, lengths = np.zeros(n_envs), np.zeros(n_envs, dtype=np.int64)
    while any(m is None for m in metrics):
        actions, _ = policy.predict(obs, deterministic=True)
        obs, rewards, dones, infos = venv.step(np.asarray(actions))
        running = np.array([m is None for m in metrics])
        returns += np.where(running, rewards, 0.0)
        lengths += running
        for i in np.flatnonzero(dones):  # a sub-env that finished runs on (auto-reset); only its first episode counts
            if metrics[i] is None:
                metrics[i] = infos[i]["episode_metrics"]
    return metrics, returns.tolist(), lengths.tolist()  # type: ignore[return-value]


def rollout(policy: SchedulerPolicy, env: gym.Env, seed: int) -> dict[str, Any]:
    """Run one episode in one env: ``env.reset(seed=seed)``, ``policy.bind(env)``, then greedy actions.

    :param policy: the scheduler (or full-control policy for ``ComTraQFull-v1``)
    :param env: an environment of ``policy.env_id``
    :param seed: the episode seed (common random numbers)
    :return: ``metrics`` (the episode metrics dict), ``history`` (``env.history()``),
        ``observations`` (T, obs_dim) at each decision, ``actions`` (T,), ``return``
    """
    obs, _ = env.reset(seed=int(seed))
    policy.bind(env, seeds=[int(seed)])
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
        "history": cast("BudgetedTrackingEnv", env.unwrapped).history(),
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
    first_seed: int
    n_seeds: int


def _limit_torch_threads() -> None:
    if worker_pool.IN_WORKER and "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_chunk(chunk: _Chunk) -> list[dict[str, Any]]:
    """Worker: build the policy and one sub-env per seed, run the chunk's episodes."""
    policy = make_policy(chunk.policy, **chunk.policy_kwargs)
    _limit_torch_threads()
    venv = make_vec_env(policy, chunk.task, chunk.noise, chunk.env_config, chunk.first_seed, chunk.n_seeds)
    try:
        episodes = run_episodes(policy, venv, chunk.first_seed)
    finally:
        venv.close()
    return [{"policy": chunk.policy, "scenario": chunk.scenario, "noise": chunk.noise, "seed": chunk.first_seed + i,
             **{k: m[k] for k in METRIC_COLUMNS}} for i, m in enumerate(episodes)]


class _InlineExecutor:
    """``submit`` runs at once in this process (``n_workers <= 1``)."""

    def submit(self, fn, *args) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # re-raised by future.result()
            future.set_exception(exc)
        return future


def _validate(policies: list[str], tasks: dict[str, Task], noises: list[str], policy_kwargs: dict[str, dict[str, Any]],
              n_seeds: int, seed_offset: int, n_workers: int) -> None:
    if not policies or not tasks or not noises:
        raise ValueError("evaluate needs at least one policy, one task and one noise preset")
    for name in policies:
        make_policy(name, **policy_kwargs.get(name, {}))  # unknown names, bad kwargs, missing models fail here
    for noise in noises:
        get_noise(noise)
    for name, task in tasks.items():
        if not isinstance(task, Task):
            raise TypeError(f"tasks[{name!r}] must be a Task (sb3_comtraq.scenario(...) or Task(load_trajectory(...), budget))")
    for label, value in (("n_seeds", n_seeds), ("seed_offset", seed_offset), ("n_workers", n_workers)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{label} must be a whole number, got {value!r}")
    if n_seeds < 1 or seed_offset < 0:
        raise ValueError(f"n_seeds must be >= 1 and seed_offset >= 0, got {n_seeds}, {seed_offset}")
    if seed_offset + n_seeds > TUNING_SEED_BASE:
        raise ValueError(f"evaluation seeds must stay below {TUNING_SEED_BASE} (threshold tuning seeds)")


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else "missing"


def run_arguments(policies: list[str], tasks: dict[str, Task], noises: list[str], n_seeds: int, seed_offset: int,
                  env_config: dict[str, Any], policy_kwargs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What determines an evaluation's results, as JSON-able data (the manifest's ``arguments``):
    tasks by name, budget and a digest of the waypoints, model files by path and digest."""
    from sb3_comtraq import __version__
    from sb3_comtraq.policies import POLICIES

    models = {}
    for name in policies:
        default = getattr(POLICIES[name], "default_model_path", None)
        if default is not None:
            path = Path(policy_kwargs.get(name, {}).get("model_path") or default).resolve()
            models[name] = {"path": str(path), "sha256": _file_digest(path)}
    return {
        "policies": policies, "noises": noises, "n_seeds": int(n_seeds), "seed_offset": int(seed_offset),
        "tasks": {label: {"name": t.name, "budget": t.budget, "n_waypoints": len(t.trajectory),
                          "waypoints_sha256": hashlib.sha256(np.ascontiguousarray(t.trajectory.waypoints).tobytes()).hexdigest()[:16]}
                  for label, t in tasks.items()},
        "env_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in sorted(env_config.items())},
        "policy_kwargs": {k: {kk: str(vv) if isinstance(vv, Path) else vv for kk, vv in v.items()} for k, v in sorted(policy_kwargs.items())},
        "models": models, "sb3_comtraq_version": __version__,
    }


def _seed_runs(missing: list[int], size: int) -> list[tuple[int, int]]:
    """Contiguous ``(first_seed, n)`` chunks of at most ``size`` seeds covering ``missing`` (sorted)."""
    runs: list[list[int]] = []
    for s in missing:
        if runs and s == runs[-1][0] + runs[-1][1] and runs[-1][1] < size:
            runs[-1][1] += 1
        else:
            runs.append([s, 1])
    return [(a, n) for a, n in runs]


def evaluate(policies: list[str], tasks: dict[str, Task], noises: list[str], n_seeds: int = 100, n_workers: int = 2,
             seed_offset: int = 0, env_config: dict[str, Any] | None = None,
             policy_kwargs: dict[str, dict[str, Any]] | None = None, progress: bool = True,
             out_dir: str | Path | None = None, overwrite: bool = False) -> pd.DataFrame:
    """Run every policy on every task and noise preset for ``n_seeds`` seeds.

    With ``out_dir``, finished chunks of episodes are saved as they complete and the result
    files are written at the end (:mod:`sb3_comtraq.run_folder`); calling again with the same
    arguments continues an interrupted run, other arguments raise ``ValueError`` unless
    ``overwrite``. A folder path that is a file (or under one) is refused before any episode.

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
    :param out_dir: output folder (None: nothing is written)
    :param overwrite: replace an ``out_dir`` that holds a run with other arguments
    :return: one row per (policy, scenario, noise, seed), columns :data:`EPISODE_COLUMNS`; the
        tuned thresholds are in ``.attrs["threshold_m"]`` (``"scenario/noise" -> metres``)
    :raises Terminated: SIGTERM arrived (finished chunks are saved; workers are stopped)
    """
    policies, noises = list(dict.fromkeys(policies)), list(dict.fromkeys(noises))
    env_config = dict(env_config or {})
    policy_kwargs = {k: dict(v) for k, v in (policy_kwargs or {}).items()}
    _validate(policies, tasks, noises, policy_kwargs, n_seeds, seed_offset, n_workers)
    arguments = run_arguments(policies, tasks, noises, n_seeds, seed_offset, env_config, policy_kwargs)
    folder = RunFolder(out_dir, arguments, overwrite) if out_dir is not None else None
    done = folder.done_rows() if folder is not None else pd.DataFrame()
    rows: list[dict[str, Any]] = done.to_dict("records")
    thresholds: dict[str, float] = folder.thresholds_m if folder is not None else {}
    _run_all(policies, tasks, noises, n_seeds, n_workers, seed_offset, env_config, policy_kwargs, progress,
             folder, rows, thresholds)
    episodes = _sorted_frame(rows, {"policy": policies, "scenario": list(tasks), "noise": noises})
    episodes.attrs["threshold_m"] = thresholds
    episodes.attrs["arguments"] = arguments
    if folder is not None:
        folder.finish(_result_files(episodes))
    return episodes


def _run_all(policies, tasks, noises, n_seeds, n_workers, seed_offset, env_config, policy_kwargs, progress,
             folder: RunFolder | None, rows: list[dict[str, Any]], thresholds: dict[str, float]) -> None:
    """Schedule every missing episode (and tuning), collect rows and thresholds in place."""
    from tqdm.auto import tqdm

    seen = {(r["policy"], r["scenario"], r["noise"], int(r["seed"])) for r in rows}
    size = max(1, min(_SEEDS_PER_CHUNK, math.ceil(n_seeds / max(n_workers, 1))))

    def chunks_for(name: str, label: str, noise: str, kwargs: dict[str, Any]) -> list[_Chunk]:
        missing = [s for s in range(seed_offset, seed_offset + n_seeds) if (name, label, noise, s) not in seen]
        return [_Chunk(name, kwargs, tasks[label], label, noise, env_config, a, n) for a, n in _seed_runs(missing, size)]

    tune = "threshold" in policies and policy_kwargs.get("threshold", {}).get("threshold_m") is None
    pool, before = worker_pool.start_pool(n_workers) if n_workers > 1 else (_InlineExecutor(), set())
    bar = tqdm(total=len(policies) * len(tasks) * len(noises) * n_seeds, initial=len(rows), desc="evaluate",
               unit="episode", disable=not progress)
    pending: dict[Future, Any] = {}

    def submit_threshold(label: str, noise: str, threshold_m: float) -> None:
        kwargs = {**policy_kwargs.get("threshold", {}), "threshold_m": threshold_m}
        for chunk in chunks_for("threshold", label, noise, kwargs):
            pending[pool.submit(_run_chunk, chunk)] = ("run", chunk.n_seeds)

    try:
        with worker_pool.terminate_on_sigterm(), bar:
            for label in tasks:
                for noise in noises:
                    key = f"{label}/{noise}"
                    if tune and key in thresholds:
                        submit_threshold(label, noise, thresholds[key])
                    elif tune and chunks_for("threshold", label, noise, {}):
                        pending[pool.submit(tune_threshold, tasks[label], noise, env_config)] = ("tune", label, noise)
                    for name in policies:
                        if name == "threshold" and tune:
                            continue
                        for chunk in chunks_for(name, label, noise, policy_kwargs.get(name, {})):
                            pending[pool.submit(_run_chunk, chunk)] = ("run", chunk.n_seeds)
            while pending:
                finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                for future in finished:
                    what = pending.pop(future)
                    if what[0] == "run":
                        chunk_rows = future.result()
                        if folder is not None:
                            folder.add_chunk(chunk_rows)
                        rows.extend(chunk_rows)
                        bar.update(what[1])
                        continue
                    _, label, noise = what
                    threshold_m = future.result().threshold_m
                    thresholds[f"{label}/{noise}"] = threshold_m
                    if folder is not None:
                        folder.add_threshold(f"{label}/{noise}", threshold_m)
                    bar.set_postfix_str(f"threshold {label}/{noise} = {threshold_m:.3f} m")
                    submit_threshold(label, noise, threshold_m)
    except BaseException:  # a failed chunk, Ctrl-C or SIGTERM: stop the workers now, keep what is saved
        if isinstance(pool, ProcessPoolExecutor):
            worker_pool.stop_workers(pool, before)
        raise
    if isinstance(pool, ProcessPoolExecutor):
        pool.shutdown(wait=True)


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
        row: dict[str, Any] = {"policy": policy, "scenario": scen, "noise": noise, "n": len(group),
                               "budget": int(group["budget"].max()), "waypoints_total": int(group["waypoints_total"].max())}
        for col in ("waypoints_followed", "waypoints_followed_pct", "mae", "goal_reached_pct", "localizations_used"):
            row[f"{col}_mean"], row[f"{col}_ci95"] = mean_ci(group[col].to_numpy())
        ref = df[(df["policy"] == REFERENCE_POLICY) & (df["scenario"] == scen) & (df["noise"] == noise)]
        paired = group.merge(ref, on="seed", suffixes=("", "_ref"))
        row["n_paired"] = len(paired)
        for col in ("mae", "waypoints_followed"):
            diff = (paired[col] - paired[f"{col}_ref"]).to_numpy(dtype=float)
            row[f"{col}_diff_mean"], row[f"{col}_diff_ci95"] = mean_ci(diff) if len(diff) else (float("nan"), float("nan"))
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


def _result_files(episodes: pd.DataFrame) -> dict[str, str]:
    """Name -> text of the result files of ``episodes``."""
    summary = summarize(episodes)
    files = {"episodes.csv": episodes.to_csv(index=False), "summary.csv": summary.to_csv(index=False),
             "summary.md": summary_markdown(summary) + "\n"}
    thresholds = episodes.attrs.get("threshold_m") or {}
    if thresholds:
        files["thresholds.csv"] = pd.DataFrame([{"scenario": k.rsplit("/", 1)[0], "noise": k.rsplit("/", 1)[1], "threshold_m": v}
                                                for k, v in thresholds.items()]).to_csv(index=False)
    return files


def write_results(episodes: pd.DataFrame, out_dir: str | Path, overwrite: bool = False) -> list[Path]:
    """Write ``episodes.csv``, ``summary.csv``, ``summary.md`` (and ``thresholds.csv`` when
    the threshold policy was tuned) atomically into ``out_dir``, with a ``manifest.json``; a
    folder holding another run is refused unless ``overwrite`` (see :class:`RunFolder`).
    ``evaluate(..., out_dir=...)`` does this itself. Returns the paths.

    :param episodes: rows as returned by :func:`evaluate`
    :param out_dir: output folder
    :param overwrite: replace a folder that holds a run with other arguments
    """
    arguments = episodes.attrs.get("arguments") or {"written_by": "write_results", "rows": len(episodes)}
    return RunFolder(out_dir, arguments, overwrite).finish(_result_files(episodes))
