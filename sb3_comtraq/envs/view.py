"""What a scheduler may know about an episode: the belief side of the environment, read-only.

Rule-based schedulers (``periodic``, ``threshold``, ``random``, ``oracle``) decide from these
numbers. An environment returns one from its public ``scheduler_view()``; through a VecEnv a
policy reads all sub-environments at once with ``venv.env_method("scheduler_view")``, which
works for in-process and subprocess VecEnvs alike. The true state is never part of it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SchedulerView"]


@dataclass(frozen=True)
class SchedulerView:
    """A snapshot of one environment's belief-side state at the current decision.

    :param step: index ``k`` of the current state (0 right after ``reset()``)
    :param n_waypoints: waypoints ``N`` of the episode's reference
    :param max_steps: steps before truncation (``N - 1 + slack_steps``)
    :param budget: active localization updates allowed in the episode (``max_steps`` when the
        env runs with ``unlimited_budget=True``)
    :param budget_left: updates still allowed
    :param steps_since_update: steps since the last active update (or since the start)
    :param belief_spread_m: ``hypot(std_x, std_y)`` of the belief's position [m]
    """

    step: int
    n_waypoints: int
    max_steps: int
    budget: int
    budget_left: int
    steps_since_update: int
    belief_spread_m: float
