"""``ComTraQFull-v0``: the agent picks motion *and* localization (the paper's vanilla DQN)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_comtraq.envs.base import BudgetedTrackingEnv

TRACK_SCALE_M = 0.1  # [m] belief tracking error is measured in waypoint radii


class ComTraQFullEnv(BudgetedTrackingEnv):
    """
    ## Description
    The simulator, belief, observation and episode of ``ComTraQ-v0`` (see its manual), but with
    no MPC: the agent chooses the control ``(a, delta)`` from a grid as well as whether to
    localize. This is the paper's "vanilla DQN" baseline.

    ## Action Space
    ``Discrete(accel_levels * steer_levels * 2)``. Action ``i`` decodes as ``localize = i % 2``,
    ``motion = i // 2``, ``a = accel_grid[motion // steer_levels]``,
    ``delta = steer_grid[motion % steer_levels]``; the grids span the input bounds evenly
    (defaults 3 accelerations x 7 steering angles = 42 actions).

    ## Observation Space
    As ``ComTraQ-v0``; ``last_cost`` holds the last tracking term below.

    ## Rewards
    ``r = -alpha * min(||p_bar - p_ref|| / 0.1 m, 10) - (1 - alpha) ||s - s_bar||``: the
    belief-mean distance to the current waypoint in waypoint radii (there is no MPC cost to use),
    and the paper's belief-error term; ``r_min`` added for a localization request with no budget left.

    ## Starting State / Episode End / Arguments
    As ``ComTraQ-v0``, plus ``accel_levels`` (default 3) and ``steer_levels`` (default 7).
    """

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        cfg = super().default_config()
        cfg.update({"accel_levels": 3, "steer_levels": 7})
        return cfg

    def __init__(self, task=None, noise="paper", render_mode=None, vehicle=None, **config: Any) -> None:
        super().__init__(task=task, noise=noise, render_mode=render_mode, vehicle=vehicle, **config)
        na, nd = int(self.config["accel_levels"]), int(self.config["steer_levels"])
        if na < 1 or nd < 1:
            raise ValueError(f"accel_levels and steer_levels must be >= 1, got {na}, {nd}")
        accel = np.linspace(-self.vehicle.accel_max, self.vehicle.accel_max, na) if na > 1 else np.zeros(1)
        steer = np.linspace(-self.vehicle.steer_max_rad, self.vehicle.steer_max_rad, nd) if nd > 1 else np.zeros(1)
        self.motion_grid = np.stack(np.meshgrid(accel, steer, indexing="ij"), axis=-1).reshape(-1, 2)
        self.action_space = gym.spaces.Discrete(2 * len(self.motion_grid))

    def decode(self, action: int) -> tuple[np.ndarray, bool]:
        """Control ``(a, delta)`` and the localize flag of a discrete action."""
        return self.motion_grid[int(action) // 2], bool(int(action) % 2)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._episode_started:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {self.action_space.n}), got {action!r}")
        u, localize = self.decode(action)
        localized = self._advance(u, localize)
        track = min(float(np.hypot(*(self.belief_mean[:2] - self._ref[self.k]))) / TRACK_SCALE_M, 10.0)
        return self._finish_step(localize, localized, track, {"control": u, "mpc_status": "none", "mpc_failed": False})
