"""SB3 callbacks for meta-training: task sampling, per-episode metrics, scenario evaluation and
a clean save on SIGTERM. Each can be named by import path in an RL Zoo YAML ``callback:`` list."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import TensorBoardOutputFormat

from sb3_comtraq.tasks import Task, meta_training_tasks, scenario


class TaskSamplerCallback(BaseCallback):
    """Cycle trajectory-budget pairs over the sub-environments (meta-training).

    Each sub-environment gets its next task through ``VecEnv.env_method("set_task", ...)``; the
    task takes effect at that sub-environment's next (automatic) reset, so a sub-environment is
    always one task ahead. Tasks are drawn without replacement from a reshuffled cycle of the
    set: the same seed gives the same sequence of handed-out tasks.

    :param n_tasks: size of the meta-training set (:func:`sb3_comtraq.meta_training_tasks`)
    :param seed: seed of both the task set and the order in which tasks are handed out
    :param tasks: an explicit task list instead of the generated set
    :param verbose: 1 prints each hand-out
    """

    def __init__(self, n_tasks: int = 100, seed: int = 0, tasks: list[Task] | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.tasks = list(tasks) if tasks is not None else meta_training_tasks(n_tasks, seed=seed)
        if not self.tasks:
            raise ValueError("TaskSamplerCallback needs at least one task")
        self.task_ids = {t.name: i for i, t in enumerate(self.tasks)}
        self._rng = np.random.default_rng(seed)
        self._cycle: list[int] = []
        self._writer = None
        #: ``(num_timesteps, env_index, task_id)`` for every task handed out, in order
        self.handed_out: list[tuple[int, int, int]] = []
        #: ``(num_timesteps, env_index, task_name)`` for every finished episode
        self.episodes: list[tuple[int, int, str]] = []

    def next_task_id(self) -> int:
        if not self._cycle:
            self._cycle = list(self._rng.permutation(len(self.tasks)))
        return int(self._cycle.pop())

    def _hand_out(self, env_index: int) -> None:
        task_id = self.next_task_id()
        self.training_env.env_method("set_task", self.tasks[task_id], indices=[env_index])
        self.handed_out.append((self.num_timesteps, env_index, task_id))

    def _on_training_start(self) -> None:
        self._writer = _tensorboard_writer(self.logger)
        for i in range(self.training_env.num_envs):
            self._hand_out(i)

    def _on_step(self) -> bool:
        for i, done in enumerate(self.locals["dones"]):
            if done:
                name = self.locals["infos"][i].get("task", "?")
                self.episodes.append((self.num_timesteps, i, name))
                if self._writer is not None:
                    self._writer.add_scalar("episode/task_id", self.task_ids.get(name, -1), self.num_timesteps)
                self._hand_out(i)
        return True


def _tensorboard_writer(logger) -> Any | None:
    for fmt in logger.output_formats:
        if isinstance(fmt, TensorBoardOutputFormat):
            return fmt.writer
    return None


class EpisodeMetricsCallback(BaseCallback):
    """Write each finished episode's metrics as TensorBoard scalars (``episode/*``), one point
    per episode at the current timestep: waypoints followed (count and fraction), MAE, goal
    reached, localizations used, budget, MPC failures, mean MPC solve time, task id."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self._writer = None
        self.n_episodes = 0

    def _on_training_start(self) -> None:
        self._writer = _tensorboard_writer(self.logger)

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if not done or "episode_metrics" not in info:
                continue
            m = info["episode_metrics"]
            self.n_episodes += 1
            scalars = {
                "waypoints_followed": m["waypoints_followed"],
                "waypoints_followed_frac": m["waypoints_followed"] / max(m["waypoints_total"], 1),
                "mae_m": m["mae"],
                "goal_reached": float(m["goal_reached"]),
                "localizations_used": m["localizations_used"],
                "budget": m["budget"],
                "mpc_failures": m["mpc_failures"],
                "mpc_solve_ms": info.get("episode_mpc_solve_ms", float("nan")),
            }
            for key, value in scalars.items():
                self.logger.record_mean(f"episode/{key}", value)
                if self._writer is not None:
                    self._writer.add_scalar(f"episode/{key}", value, self.num_timesteps)
        return True


def run_episode(model, env: gym.Env, seed: int) -> dict[str, Any]:
    """One deterministic episode of ``model`` (anything with SB3's ``predict``)."""
    obs, _ = env.reset(seed=seed)
    done = False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(int(action))
        done = terminated or truncated
    return info["episode_metrics"]


class ScenarioEvalCallback(BaseCallback):
    """Every ``eval_freq`` steps, run the model on the built-in scenarios (fixed seeds, common
    random numbers) and keep the model with the lowest mean MAE as ``best_model.zip``.

    :param eval_freq: evaluate every this many calls (vec-env steps)
    :param scenarios: scenario names
    :param n_eval_episodes: seeds per scenario
    :param best_model_save_path: folder for ``best_model.zip`` (``None``: do not save)
    :param env_id: environment id to evaluate on
    :param env_kwargs: keyword arguments of the evaluation environments
    """

    def __init__(self, eval_freq: int = 10_000, scenarios: tuple[str, ...] = ("scenario1", "scenario2"), n_eval_episodes: int = 5, best_model_save_path: str | None = None, env_id: str = "ComTraQ-v0", env_kwargs: dict[str, Any] | None = None, verbose: int = 1) -> None:
        super().__init__(verbose)
        self.eval_freq = int(eval_freq)
        self.scenarios = tuple(scenarios)
        self.n_eval_episodes = int(n_eval_episodes)
        self.best_model_save_path = best_model_save_path
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.best_mae = float("inf")
        self.results: list[dict[str, float]] = []
        self._envs: dict[str, gym.Env] = {}

    def _init_callback(self) -> None:
        for name in self.scenarios:
            self._envs[name] = gym.make(self.env_id, task=scenario(name), **self.env_kwargs)

    def evaluate(self) -> dict[str, float]:
        row: dict[str, float] = {"timesteps": float(self.num_timesteps)}
        for name, env in self._envs.items():
            metrics = [run_episode(self.model, env, seed=10_000 + s) for s in range(self.n_eval_episodes)]
            row[f"{name}/mae_m"] = float(np.mean([m["mae"] for m in metrics]))
            row[f"{name}/waypoints_followed_frac"] = float(np.mean([m["waypoints_followed"] / m["waypoints_total"] for m in metrics]))
            row[f"{name}/goal_reached"] = float(np.mean([m["goal_reached"] for m in metrics]))
            row[f"{name}/localizations_used"] = float(np.mean([m["localizations_used"] for m in metrics]))
        row["mean_mae_m"] = float(np.mean([row[f"{n}/mae_m"] for n in self._envs]))
        return row

    def _on_step(self) -> bool:
        if self.eval_freq <= 0 or self.n_calls % self.eval_freq != 0:
            return True
        row = self.evaluate()
        self.results.append(row)
        for key, value in row.items():
            if key != "timesteps":
                self.logger.record(f"eval/{key}", value)
        if row["mean_mae_m"] < self.best_mae:
            self.best_mae = row["mean_mae_m"]
            if self.best_model_save_path is not None:
                os.makedirs(self.best_model_save_path, exist_ok=True)
                self.model.save(Path(self.best_model_save_path) / "best_model")
            if self.verbose:
                print(f"eval @ {self.num_timesteps}: new best mean MAE {self.best_mae:.4f} m")
        self.logger.dump(self.num_timesteps)
        return True

    def _on_training_end(self) -> None:
        for env in self._envs.values():
            env.close()


class GracefulShutdownCallback(BaseCallback):
    """Turn SIGTERM into ``KeyboardInterrupt`` during training, so that the trainer's (or RL
    Zoo's) Ctrl-C handling saves the model instead of the process dying mid-update."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self._previous = None

    def _on_training_start(self) -> None:
        def handler(signum, frame):  # noqa: ARG001
            raise KeyboardInterrupt(f"signal {signum}")

        try:
            self._previous = signal.signal(signal.SIGTERM, handler)
        except ValueError:  # not in the main thread: nothing to install
            self._previous = None

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            self._previous = None
