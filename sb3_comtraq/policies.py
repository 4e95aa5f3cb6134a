"""Localization schedulers behind one interface: the paper's baselines, extras and the learned ones.

Every policy has SB3's ``predict(observation, state=None, episode_start=None,
deterministic=True) -> (action, state)``, so it can be passed to
:func:`stable_baselines3.common.evaluation.evaluate_policy`, and a :meth:`SchedulerPolicy.reset`
hook that binds it to the *unwrapped* environment at the start of an episode. Rule-based
policies read the belief side of that environment (``budget_left``, ``belief_std``, the step
index ``k``, ``n_waypoints``, ``task``), never the true state. Only ``oracle`` is defined by
the truth: it localizes every step and :meth:`SchedulerPolicy.prepare_task` lifts its budget
to the episode length.

================ =================== ==========================================================
name             env id              what it does
================ =================== ==========================================================
``passive``      ``ComTraQ-v0``      MPC, never localizes (paper baseline 1)
``periodic``     ``ComTraQ-v0``      MPC, localizes every ``N / B`` steps (paper baseline 3)
``threshold``    ``ComTraQ-v0``      MPC, localizes when the belief position spread exceeds a
                                     threshold tuned to spend the budget (event-triggered)
``oracle``       ``ComTraQ-v0``      MPC with the true state every step, no budget (upper bound)
``random``       ``ComTraQ-v0``      MPC, ``B`` distinct random steps per episode (seeded)
``dqn``          ``ComTraQFull-v0``  vanilla DQN choosing motion and localization (baseline 2)
``comtraq``      ``ComTraQ-v0``      MPC + the meta-trained DQN scheduler (the method)
================ =================== ==========================================================

With ``evaluate_policy``, bind a rule-based policy once to the single sub-environment,
``policy.reset(vec_env.envs[0].unwrapped)``: it reads the live environment state, so the
binding survives the VecEnv's automatic resets.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from sb3_comtraq.tasks import Task

__all__ = [
    "DEFAULT_MODEL_PATHS",
    "POLICIES",
    "ComTraQPolicy",
    "OraclePolicy",
    "PassivePolicy",
    "PeriodicPolicy",
    "RandomPolicy",
    "SchedulerPolicy",
    "ThresholdPolicy",
    "VanillaDQNPolicy",
    "make_policy",
]

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
#: Where ``make train`` puts the shipped models.
DEFAULT_MODEL_PATHS = {
    "comtraq": PRETRAINED_DIR / "comtraq_dqn.zip",
    "dqn": PRETRAINED_DIR / "vanilla_dqn.zip",
}


class SchedulerPolicy:
    """Base class: SB3's ``predict`` signature plus a per-episode :meth:`reset` hook.

    Subclasses implement :meth:`_act` (one decision for the bound environment's current step)
    and optionally :meth:`_reset` and :meth:`_act_from_obs` (a decision from the observation
    alone, used when no environment is bound).
    """

    #: registry name
    name: ClassVar[str] = ""
    #: the environment the policy acts in
    env_id: ClassVar[str] = "ComTraQ-v0"

    def __init__(self) -> None:
        self.env: Any = None

    # -- template methods ----------------------------------------------------------------------
    def prepare_task(self, task: Task, env_config: dict[str, Any] | None = None) -> Task:
        """The task this policy is evaluated on; the budgeted task unchanged, except for
        ``oracle``.

        :param task: the evaluation task
        :param env_config: environment config of the evaluation (e.g. ``slack_steps``)
        """
        return task

    def reset(self, env: Any, seed: int | None = None) -> None:
        """Bind to the unwrapped environment after its ``reset()``, for a new episode.

        :param env: the environment (wrappers are removed via ``.unwrapped``)
        :param seed: the episode seed, for policies that draw (``random``)
        """
        self.env = getattr(env, "unwrapped", env)
        self._reset(seed)

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """SB3-compatible prediction.

        :param observation: one observation ``(obs_dim,)`` or a batch ``(n_envs, obs_dim)``
        :param state: recurrent state (unused, returned as is)
        :param episode_start: per-env flags of a new episode (SB3's VecEnv convention)
        :param deterministic: unused by rule-based policies
        :return: the action(s) (shape ``()`` for one observation, ``(n_envs,)`` for a batch) and
            ``state``
        """
        obs = np.asarray(observation, dtype=np.float32)
        batched = obs.ndim == 2
        rows = obs if batched else obs[None, :]
        if self.env is not None:
            if len(rows) != 1:
                raise ValueError(f"{self.name}: bound to one environment but got {len(rows)} observations; "
                                 "use a single-env VecEnv or call predict once per environment")
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
                self._reset(None)
            actions = np.array([self._act()], dtype=np.int64)
        else:
            actions = np.array([self._act_from_obs(row) for row in rows], dtype=np.int64)
        return (actions if batched else actions[0]), state

    # -- hooks -----------------------------------------------------------------------------------
    def _reset(self, seed: int | None) -> None:
        """Per-episode set-up (the bound env is already reset)."""

    def _act(self) -> int:
        raise NotImplementedError

    def _act_from_obs(self, obs: np.ndarray) -> int:
        raise RuntimeError(f"policy {self.name!r} needs the environment: call policy.reset(env) after env.reset() "
                           "(with a VecEnv: policy.reset(vec_env.envs[0].unwrapped))")

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class PassivePolicy(SchedulerPolicy):
    """Never localizes (passive localization only)."""

    name = "passive"

    def _act(self) -> int:
        return 0

    def _act_from_obs(self, obs: np.ndarray) -> int:
        return 0


class PeriodicPolicy(SchedulerPolicy):
    """Localizes every ``N / B`` steps, spread evenly over the reference: the ``j``-th update
    (``j = 1..B``) happens at the first step whose resulting state index reaches
    ``(j - 1/2) * N / B``, so that every update falls inside the reference (none wasted on the
    exact initial belief or after the goal). Never over budget."""

    name = "periodic"

    def _act(self) -> int:
        env = self.env
        budget = env.task.budget
        if budget <= 0 or env.budget_left <= 0:
            return 0
        used = budget - env.budget_left
        period = env.n_waypoints / budget  # [steps]
        return int(env.k + 1 >= (used + 0.5) * period - 1e-9)


class ThresholdPolicy(SchedulerPolicy):
    """Event-triggered: localizes when the belief position spread exceeds ``threshold_m``.

    The spread is ``hypot(std_x, std_y)`` of the particle belief [m]. Evaluation tunes the
    threshold per task and noise so that the budget is spent (see
    :func:`sb3_comtraq.evaluation.tune_threshold`).

    :param threshold_m: trigger level [m]; ``None`` until tuned
    """

    name = "threshold"

    def __init__(self, threshold_m: float | None = None) -> None:
        super().__init__()
        if threshold_m is not None and not (np.isfinite(threshold_m) and threshold_m >= 0):
            raise ValueError(f"threshold_m must be a finite number >= 0 [m], got {threshold_m!r}")
        self.threshold_m = threshold_m

    def _check_tuned(self) -> float:
        if self.threshold_m is None:
            raise RuntimeError("threshold policy has no threshold: pass threshold_m=... or tune it with "
                               "sb3_comtraq.evaluation.tune_threshold(task, noise)")
        return float(self.threshold_m)

    def _reset(self, seed: int | None) -> None:
        self._check_tuned()

    def _act(self) -> int:
        env = self.env
        if env.budget_left <= 0:
            return 0
        return int(float(np.hypot(env.belief_std[0], env.belief_std[1])) > self._check_tuned())

    def _act_from_obs(self, obs: np.ndarray) -> int:
        from sb3_comtraq.envs.base import OBS_NAMES, POS_SCALE_M

        threshold_m = self._check_tuned()
        spread_m = float(obs[OBS_NAMES.index("pos_spread")]) * POS_SCALE_M  # clipped at 0.5 m
        has_budget = float(obs[OBS_NAMES.index("budget_frac")]) > 0
        return int(has_budget and spread_m > threshold_m)

    def __repr__(self) -> str:
        return f"ThresholdPolicy(threshold_m={self.threshold_m!r})"


class OraclePolicy(SchedulerPolicy):
    """Localizes every step with an unlimited budget: tracking from the true state, the upper
    bound. :meth:`prepare_task` gives it a budget equal to the episode's maximum length."""

    name = "oracle"

    def prepare_task(self, task: Task, env_config: dict[str, Any] | None = None) -> Task:
        from sb3_comtraq.envs.base import BudgetedTrackingEnv

        slack = (env_config or {}).get("slack_steps", BudgetedTrackingEnv.default_config()["slack_steps"])
        max_steps = len(task.trajectory.waypoints) - 1 + int(slack)
        return Task(task.trajectory, budget=max(max_steps, task.budget), name=task.name)

    def _act(self) -> int:
        return 1

    def _act_from_obs(self, obs: np.ndarray) -> int:
        return 1


class RandomPolicy(SchedulerPolicy):
    """Localizes at ``B`` distinct steps drawn uniformly among the ``N - 1`` steps of the
    reference, a fresh draw per episode. With an episode seed (as the evaluator passes) the
    schedule depends only on ``(seed, episode seed)``.

    :param seed: seed of the policy's own generator
    """

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._steps: frozenset[int] = frozenset()

    def _reset(self, seed: int | None) -> None:
        rng = np.random.default_rng([self.seed, int(seed)]) if seed is not None else self._rng
        n_steps = max(self.env.n_waypoints - 1, 1)
        budget = min(self.env.task.budget, n_steps)
        self._steps = frozenset(int(k) for k in rng.choice(n_steps, size=budget, replace=False))

    def _act(self) -> int:
        return int(self.env.k in self._steps and self.env.budget_left > 0)

    def __repr__(self) -> str:
        return f"RandomPolicy(seed={self.seed})"


class _SB3ModelPolicy(SchedulerPolicy):
    """A saved SB3 DQN; ``predict`` is the model's greedy action."""

    default_model_path: ClassVar[Path]
    #: what the model is, for error messages
    what: ClassVar[str] = ""

    def __init__(self, model_path: str | Path | None = None, device: str = "cpu") -> None:
        super().__init__()
        path = Path(model_path) if model_path is not None else self.default_model_path
        if not path.is_file():
            hint = (f"produce it with `make train` (or `comtraq train`), or point to a model: model_path=..., "
                    f"`comtraq evaluate --{self.name}-model ZIP`, `comtraq plot --model ZIP`"
                    if model_path is None else "check the path")
            raise FileNotFoundError(f"{self.what} model not found at {path}; {hint}")
        from stable_baselines3 import DQN

        try:
            self.model = DQN.load(path, device=device)
        except Exception as exc:  # a zip that is not an SB3 model
            raise ValueError(f"{path} is not a loadable SB3 DQN model ({type(exc).__name__}: {exc})") from exc
        self.model_path = path
        self._checked_env: int | None = None

    def _reset(self, seed: int | None) -> None:
        if self._checked_env == id(self.env):
            return
        env_obs, model_obs = self.env.observation_space, self.model.observation_space
        env_act, model_act = self.env.action_space, self.model.action_space
        if env_obs.shape != model_obs.shape or getattr(env_act, "n", None) != getattr(model_act, "n", None):
            raise ValueError(
                f"{self.model_path} was trained for observations {model_obs.shape} and {model_act} but "
                f"{self.env_id} has {env_obs.shape} and {env_act}; retrain it with `make train`")
        self._checked_env = id(self.env)

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return self.model.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(model_path={str(self.model_path)!r})"


class ComTraQPolicy(_SB3ModelPolicy):
    """The meta-trained DQN scheduler of ComTraQ-MPC (``Discrete(2)`` on ``ComTraQ-v0``).

    :param model_path: SB3 ``.zip``; default ``sb3_comtraq/pretrained/comtraq_dqn.zip``
    :param device: torch device for inference
    """

    name = "comtraq"
    env_id = "ComTraQ-v0"
    default_model_path = DEFAULT_MODEL_PATHS["comtraq"]
    what = "ComTraQ scheduler"


class VanillaDQNPolicy(_SB3ModelPolicy):
    """The paper's vanilla DQN: motion and localization from one ``Discrete(42)`` action on
    ``ComTraQFull-v0``.

    :param model_path: SB3 ``.zip``; default ``sb3_comtraq/pretrained/vanilla_dqn.zip``
    :param device: torch device for inference
    """

    name = "dqn"
    env_id = "ComTraQFull-v0"
    default_model_path = DEFAULT_MODEL_PATHS["dqn"]
    what = "vanilla DQN"


#: Registry: name -> policy class.
POLICIES: dict[str, type[SchedulerPolicy]] = {
    cls.name: cls
    for cls in (PassivePolicy, PeriodicPolicy, ThresholdPolicy, OraclePolicy, RandomPolicy, VanillaDQNPolicy, ComTraQPolicy)
}


def make_policy(name: str, **kwargs: Any) -> SchedulerPolicy:
    """Build a registered policy by name.

    :param name: one of :data:`POLICIES`
    :param kwargs: constructor arguments (``threshold_m`` for ``threshold``, ``seed`` for
        ``random``, ``model_path`` / ``device`` for ``comtraq`` and ``dqn``)
    :raises ValueError: unknown name or constructor argument
    :raises FileNotFoundError: a model file is missing
    """
    try:
        cls = POLICIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICIES)}") from None
    try:
        inspect.signature(cls).bind(**kwargs)
    except TypeError as exc:
        raise ValueError(f"bad arguments {sorted(kwargs)} for policy {name!r} ({exc}); "
                         f"it accepts {list(inspect.signature(cls).parameters)}") from None
    return cls(**kwargs)
