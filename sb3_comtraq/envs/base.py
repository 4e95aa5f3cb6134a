"""The budgeted-POMDP simulator shared by both environments.

One step of the paper's loop (:meth:`BudgetedTrackingEnv._advance`): the plant moves, the belief
is propagated, and an active localization update collapses it if requested and budget remains.
Subclasses decide the control (the MPC, or the agent itself) and the reward's tracking term.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_comtraq import dynamics
from sb3_comtraq.belief import ParticleBelief
from sb3_comtraq.dynamics import PSI, V, VehicleParams
from sb3_comtraq.envs.view import SchedulerView
from sb3_comtraq.metrics import episode_metrics
from sb3_comtraq.noise import SlipModel, get_noise
from sb3_comtraq.tasks import Task, resolve_task

#: Look-ahead offsets [waypoints] of the reference heading changes in the observation.
PREVIEW_OFFSETS = np.array([2, 4, 8, 16])
POS_SCALE_M = 0.5  # [m] belief errors and spreads are divided by this
BUDGET_SCALE = 50.0  # absolute budget divided by this
STEPS_SCALE = 50.0  # steps since the last update divided by this
COST_SCALE = 0.1  # [m^2] the MPC cost enters the observation as tanh(cost / COST_SCALE)

OBS_NAMES = (
    "along_track_err", "cross_track_err", "heading_err", "speed",
    "pos_spread", "heading_spread",
    "budget_left", "budget_frac", "traj_left_frac", "steps_since_update", "budget_per_step_left",
    *(f"ref_turn_{o}" for o in PREVIEW_OFFSETS),
    "last_cost",
    "update_overdue",
)


class BudgetedTrackingEnv(gym.Env):
    """Common machinery; see :class:`sb3_comtraq.envs.ComTraQEnv` for the manual."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        return {
            "horizon": 10,  # MPC prediction horizon [steps]
            "mpc_backend": "fast",  # "fast" (Clarabel direct) | "cvxpy" | "slsqp"
            "n_particles": 1000,  # particle-filter size
            "alpha": 0.5,  # weight of the tracking term vs the belief-error term in the reward
            "r_min": -1.0,  # added to the reward of a localization request with no budget left
            "reward_clip": 1.0,  # the step's tracking + belief terms are clipped to [-reward_clip, 0] (None: off)
            "slack_steps": 25,  # steps after the reference ends before truncation [steps]
            "goal_radius_m": 0.1,  # goal and waypoint radius [m]
            "reward": "paper",  # "paper" (r_DQN of the paper) | "true_tracking" (ablation)
            "slam_noise_std": (0.0, 0.0, 0.0, 0.0),  # active-update noise (x [m], y [m], v [m/s], psi [rad])
            "unlimited_budget": False,  # True: the budget is max_steps, one update per step (the oracle's bound)
        }

    def __init__(self, task: Task | str | None = None, noise: str | SlipModel | list[str | SlipModel] = "paper", render_mode: str | None = None, vehicle: VehicleParams | None = None, **config: Any) -> None:
        self.config = self.default_config()
        self.configure(config)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if self.config["reward"] not in ("paper", "true_tracking"):
            raise ValueError(f"reward must be 'paper' or 'true_tracking', got {self.config['reward']!r}")
        self.render_mode = render_mode
        self.vehicle = vehicle or VehicleParams()
        choices = noise.split(",") if isinstance(noise, str) else list(noise) if isinstance(noise, (list, tuple)) else [noise]
        self._noise_choices = [get_noise(n) for n in choices]
        self.noise = self._noise_choices[0]
        self.belief = ParticleBelief(self.config["n_particles"], self.vehicle, self.config["slam_noise_std"])
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(len(OBS_NAMES),), dtype=np.float32)
        self._pending_task: Task | None = None
        self._set_task_now(resolve_task(task))
        self._renderer = None
        self._episode_started = False

    # -- configuration -------------------------------------------------------------------------
    def configure(self, config: dict[str, Any]) -> None:
        """Update the config; unknown keys fail loudly so that typos are caught."""
        unknown = sorted(set(config) - set(self.config))
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown} for {type(self).__name__}; valid keys: {sorted(self.config)}")
        self.config.update(config)

    def set_task(self, task: Task | str) -> None:
        """Use ``task`` (a :class:`Task` or a scenario name) from the next ``reset()`` on."""
        self._pending_task = resolve_task(task)

    @property
    def task(self) -> Task:
        """The task of the current episode."""
        return self._task

    def _set_task_now(self, task: Task) -> None:
        self._task = task
        ref = task.trajectory.waypoints
        headings = task.trajectory.headings
        n = len(ref)
        self.n_waypoints = n
        self.max_steps = n - 1 + int(self.config["slack_steps"])
        pad = self.max_steps + self.config["horizon"] + int(PREVIEW_OFFSETS.max()) + 2
        self._ref = np.concatenate([ref, np.repeat(ref[-1:], pad - n, axis=0)])
        self._ref_heading = np.concatenate([headings, np.repeat(headings[-1:], pad - n)])
        idx = np.arange(self.max_steps + 1)[:, None] + PREVIEW_OFFSETS[None, :]
        turn = dynamics.wrap_angle(self._ref_heading[idx] - self._ref_heading[: self.max_steps + 1, None])
        self._preview = (turn / np.pi).astype(np.float32)

    # -- episode -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "task" in options:
            self._pending_task = resolve_task(options["task"])
        if self._pending_task is not None:
            self._set_task_now(self._pending_task)
            self._pending_task = None
        if len(self._noise_choices) > 1:  # a mixture of presets: one per episode
            self.noise = self._noise_choices[int(self.np_random.integers(len(self._noise_choices)))]
        # Common random numbers: the episode's unit slip sequence is fixed here, whatever the actions.
        self._eps = self.np_random.standard_normal(self.max_steps + 1)
        self.last_slip_rad = 0.0
        belief_rng = np.random.default_rng(self.np_random.integers(2**63))
        self.k = 0
        self.state = np.array([self._ref[0, 0], self._ref[0, 1], 0.0, self._ref_heading[0]])
        self.belief.reset(self.state, belief_rng)
        self.belief_mean, self.belief_std = self.belief.mean_and_std()
        self.budget_left = self.budget
        self.localizations = 0
        self.mpc_failures = 0
        self.last_cost = 0.0
        self.goal_reached = False
        self._true_xy = np.empty((self.max_steps + 1, 2))
        self._belief_xy = np.empty((self.max_steps + 1, 2))
        self._belief_spread = np.zeros(self.max_steps + 1)
        self._localized_at = np.zeros(self.max_steps + 1, dtype=bool)
        self._true_xy[0] = self.state[:2]
        self._belief_xy[0] = self.belief_mean[:2]
        self._episode_started = True
        self._on_reset()
        return self._observation(), {"task": self._task.name, "noise": self.noise.name, "budget_left": self.budget_left}

    @property
    def unit_slip(self) -> np.ndarray:
        """The episode's unit slip sequence ``eps_k`` (read-only view), fixed at reset."""
        view = self._eps.view()
        view.flags.writeable = False
        return view

    def _on_reset(self) -> None:
        """Hook for subclasses (e.g. clear the MPC's previous plan)."""

    def _advance(self, u: np.ndarray, localize: bool) -> bool:
        """Plant moves, belief propagates, optional active update. Returns whether it localized."""
        slip_std = self.noise.sigma(u, self.vehicle)
        self.last_slip_rad = slip_std * self._eps[self.k]
        self.state = dynamics.step(self.state, u, self.last_slip_rad, self.vehicle)
        self.belief.predict(u, slip_std)
        localized = bool(localize) and self.budget_left > 0
        if localized:
            self.belief.localize(self.state)
            self.budget_left -= 1
            self.localizations += 1
        self.belief_mean, self.belief_std = self.belief.mean_and_std()
        self.k += 1
        self._true_xy[self.k] = self.state[:2]
        self._belief_xy[self.k] = self.belief_mean[:2]
        self._belief_spread[self.k] = float(np.hypot(self.belief_std[0], self.belief_std[1]))
        self._localized_at[self.k] = localized
        return localized

    def _finish_step(self, localize: bool, localized: bool, tracking_cost: float, extra_info: dict[str, Any]) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Reward, episode end and info after :meth:`_advance` (shared by both envs)."""
        cfg = self.config
        ref_now = self._ref[self.k]
        tracking_error = float(np.hypot(*(self.state[:2] - ref_now)))
        diff = self.state - self.belief_mean
        diff[PSI] = dynamics.wrap_angle(diff[PSI])
        belief_error = float(np.linalg.norm(diff))
        if cfg["reward"] == "paper":
            r_track = -cfg["alpha"] * tracking_cost
        else:
            r_track = -cfg["alpha"] * tracking_error
        r_belief = -(1.0 - cfg["alpha"]) * belief_error
        over_budget = bool(localize) and not localized
        # R_min is added, not substituted: with the literal substitution a request at zero budget
        # *earns* reward whenever the step's own penalty exceeds |R_min|, and DQN learns to ask.
        reward = r_track + r_belief
        if cfg["reward_clip"] is not None:  # DQN's reward clipping: a lost robot must not swamp the TD targets
            reward = max(reward, -float(cfg["reward_clip"]))
        reward += float(cfg["r_min"]) if over_budget else 0.0
        self.last_cost = tracking_cost
        at_end = self.k >= self.n_waypoints - 1
        self.goal_reached = at_end and float(np.hypot(*(self.state[:2] - self._ref[self.n_waypoints - 1]))) <= cfg["goal_radius_m"]
        terminated = bool(self.goal_reached)
        truncated = not terminated and self.k >= self.max_steps
        info = {
            "true_position": self.state[:2].copy(),
            "belief_position": self.belief_mean[:2].copy(),
            "belief_spread_m": float(self._belief_spread[self.k]),
            "budget_left": self.budget_left,
            "localize_requested": bool(localize),
            "localized": localized,
            "over_budget_request": over_budget,
            "tracking_error_m": tracking_error,
            "slip_rad": float(self.last_slip_rad),
            "belief_error": belief_error,
            "reward_tracking": r_track,
            "reward_belief": r_belief,
            "mpc_failures": self.mpc_failures,
            "goal_reached": self.goal_reached,
            "task": self._task.name,
            "noise": self.noise.name,
            **extra_info,
        }
        if terminated or truncated:
            info["episode_metrics"] = self.episode_metrics()
        return self._observation(), reward, terminated, truncated, info

    def episode_metrics(self) -> dict[str, float | int | bool]:
        """Metrics of the episode so far, on the true path."""
        return episode_metrics(
            self._true_xy[: self.k + 1], self._task.trajectory.waypoints,
            goal_reached=self.goal_reached, localizations_used=self.localizations,
            budget=self.budget, mpc_failures=self.mpc_failures, radius_m=self.config["goal_radius_m"],
        )

    def history(self) -> dict[str, np.ndarray]:
        """Time series of the episode so far (for plots): true and belief positions, belief
        spread [m] and the steps at which an active update happened."""
        n = self.k + 1
        return {
            "reference": self._task.trajectory.waypoints,
            "true_xy": self._true_xy[:n].copy(),
            "belief_xy": self._belief_xy[:n].copy(),
            "belief_spread_m": self._belief_spread[:n].copy(),
            "localized": self._localized_at[:n].copy(),
        }

    # -- observation ---------------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        k = min(self.k, self.max_steps)
        mean, std = self.belief_mean, self.belief_std
        ref_heading = self._ref_heading[k]
        dx, dy = mean[0] - self._ref[k, 0], mean[1] - self._ref[k, 1]
        c, s = np.cos(ref_heading), np.sin(ref_heading)
        budget = self.budget
        steps_left = max(self.n_waypoints - 1 - self.k, 0)
        obs = np.empty(len(OBS_NAMES), dtype=np.float64)
        obs[0] = (c * dx + s * dy) / POS_SCALE_M
        obs[1] = (-s * dx + c * dy) / POS_SCALE_M
        obs[2] = dynamics.wrap_angle(mean[PSI] - ref_heading) / np.pi
        obs[3] = mean[V] / self.vehicle.speed_max
        obs[4] = self._belief_spread[k] / POS_SCALE_M  # hypot of the x, y stds, stored by _advance
        obs[5] = std[PSI] / np.pi
        obs[6] = self.budget_left / BUDGET_SCALE
        obs[7] = self.budget_left / budget if budget > 0 else 0.0
        obs[8] = steps_left / max(self.n_waypoints - 1, 1)
        obs[9] = self.belief.steps_since_update / STEPS_SCALE
        obs[10] = 10.0 * self.budget_left / max(steps_left, 1)
        obs[11 : 11 + len(PREVIEW_OFFSETS)] = self._preview[k]
        obs[15] = np.tanh(self.last_cost / COST_SCALE)
        # steps since the last update over the even spacing of the remaining budget, halved:
        # 0.5 = due now on an even schedule, 1 = twice overdue (0 without budget)
        obs[16] = 0.5 * self.belief.steps_since_update * self.budget_left / max(steps_left, 1)
        return np.clip(obs, -1.0, 1.0).astype(np.float32)

    # -- rendering -----------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if not self._episode_started:
            raise RuntimeError("call reset() before render()")
        from sb3_comtraq.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer()
        return self._renderer.draw(self.history(), self.belief.particles)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- belief-side view for schedulers, budget option, JSON-able spec (eval engineer's hunk) ---
    @property
    def budget(self) -> int:
        """Updates allowed per episode: the task's budget, or ``max_steps`` with ``unlimited_budget``."""
        return self.max_steps if self.config["unlimited_budget"] else self._task.budget

    def scheduler_view(self) -> SchedulerView:
        """The belief side of the current step, for rule-based schedulers (never the true state)."""
        return SchedulerView(step=int(self.k), n_waypoints=int(self.n_waypoints), max_steps=int(self.max_steps),
                             budget=int(self.budget), budget_left=int(self.budget_left),
                             steps_since_update=int(self.belief.steps_since_update),
                             belief_spread_m=float(np.hypot(self.belief_std[0], self.belief_std[1])))

    _spec = None

    @property
    def spec(self):
        return self._spec

    @spec.setter
    def spec(self, spec) -> None:  # gym.make stores the kwargs here: a Task becomes its JSON-able dict
        if spec is not None and isinstance(spec.kwargs.get("task"), Task):
            spec = dataclasses.replace(spec, kwargs={**spec.kwargs, "task": spec.kwargs["task"].to_dict()})
        self._spec = spec
