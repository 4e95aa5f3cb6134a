"""An SB3 ``VecEnv`` over the batched simulator: ``N`` ComTraQ episodes stepped as arrays.

``make_comtraq_vec_env(16)`` gives one :class:`~sb3_comtraq.simulator.BatchSimulator` of 16
episodes in this process; ``n_processes=2`` splits them over 2 processes, this one and a worker,
each stepping its share as one batch, with one message per worker per batch step (SB3's
``SubprocVecEnv`` sends one per env, and its pipe round trip costs as much as a step here). This
process steps the first share while the workers step theirs, rather than waiting for them: on a
2-core machine two processes then share the two cores, not three.

SB3 semantics throughout: auto-reset with ``info["terminal_observation"]`` and
``info["TimeLimit.truncated"]``, ``reset_infos``, ``seed`` / ``set_options`` applied at the next
``reset()``, ``env_method`` / ``get_attr`` / ``set_attr`` with ``indices`` reaching the sub-envs
(:class:`~sb3_comtraq.envs.ComTraQEnv` views of the batch slots, so
``env_method("set_task", task, indices=[i])`` switches one sub-env's task at its next reset),
``render()`` (tiled ``rgb_array`` frames). Each sub-env seeds its own generator exactly as a
single env does, so with the same seeds the episodes equal those of ``N`` single envs in a
``DummyVecEnv``. Rewards are float32 like ``DummyVecEnv``'s.

Workers are daemon processes that end with their parent: they exit on pipe EOF, and on Linux
the kernel kills them when the parent dies (``PR_SET_PDEATHSIG``), SIGKILL included.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from sb3_comtraq.simulator import BatchSimulator

_ENV_CLASSES = {
    "ComTraQ-v1": ("sb3_comtraq.envs.comtraq", "ComTraQEnv", False),
    "ComTraQFull-v1": ("sb3_comtraq.envs.full", "ComTraQFullEnv", True),
}


def _env_class(env_id: str):
    if env_id not in _ENV_CLASSES:
        raise ValueError(f"unknown env_id {env_id!r}; choose one of {sorted(_ENV_CLASSES)}")
    module, name, full = _ENV_CLASSES[env_id]
    return getattr(__import__(module, fromlist=[name]), name), full


class _Batch:
    """One simulator of ``n`` slots, its sub-env views and their generators, with SB3's
    auto-reset: the part that runs in this process or in a worker."""

    def __init__(self, env_id: str, n: int, env_kwargs: dict[str, Any]) -> None:
        cls, full = _env_class(env_id)
        kwargs = dict(env_kwargs)
        render_mode = kwargs.pop("render_mode", None)
        self.sim = BatchSimulator(n, full=full, **kwargs)
        self.envs = [cls.view(self.sim, i, render_mode) for i in range(n)]

    def reset(self, seeds: Sequence[int | None], options: Sequence[dict]) -> tuple[np.ndarray, list[dict]]:
        infos = [env.reset(seed=seed, options=opt or None)[1] for env, seed, opt in zip(self.envs, seeds, options)]
        return self.sim.observations(), infos

    def step(self, actions: np.ndarray) -> tuple:
        obs, rewards, terminated, truncated, infos = self.sim.step(actions)
        dones = terminated | truncated
        reset_infos: dict[int, dict] = {}
        for info, trunc, term in zip(infos, truncated.tolist(), terminated.tolist()):
            info["TimeLimit.truncated"] = trunc and not term
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = obs[i].copy()
            reset_infos[int(i)] = self.envs[i].reset()[1]
        if reset_infos:
            idx = np.array(sorted(reset_infos))
            obs[idx] = self.sim.observations(idx)
        return obs, rewards.astype(np.float32), dones, infos, reset_infos

    def call(
        self,
        what: str,
        name: str,
        indices: Sequence[int],
        args: tuple = (),
        kwargs: dict | None = None,
        value: Any = None,
    ) -> list[Any]:
        targets = [self.envs[i] for i in indices]
        if what == "env_method":
            return [getattr(env, name)(*args, **(kwargs or {})) for env in targets]
        if what == "get_attr":
            return [getattr(env, name) for env in targets]
        if what == "set_attr":
            for env in targets:
                setattr(env, name, value)
            return [None] * len(targets)
        if what == "render":
            return [env.render() for env in targets]
        raise ValueError(f"unknown request {what!r}")

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _pack_infos(infos: list[dict]) -> tuple:
    """The step infos of a batch as columns, for the pipe: pickling ``n`` dicts of ~20 scalars
    and three small arrays each cost ~80 us per 8 envs each way, the columns about a third.

    :return: ``(keys, columns, extras)``: the keys every info has, one list (or one stacked
        array, for equal-shaped arrays) per key, and ``{i: {key: value}}`` for the keys only some
        infos have (``terminal_observation``, ``episode_metrics``, ...)
    """
    n_keys = len(infos[0])
    same = all(len(info) == n_keys for info in infos)
    keys = list(infos[0]) if same else [k for k in infos[0] if all(k in info for info in infos)]
    cols: list[Any] = [list(c) for c in zip(*[[info[k] for k in keys] for info in infos])]
    for j, vals in enumerate(cols):
        if type(vals[0]) is np.ndarray:
            shape, dtype = vals[0].shape, vals[0].dtype
            if all(type(v) is np.ndarray and v.shape == shape and v.dtype == dtype for v in vals):
                cols[j] = np.array(vals)
    extras = (
        {}
        if same
        else {
            i: {k: v for k, v in info.items() if k not in keys}
            for i, info in enumerate(infos)
            if len(info) != len(keys)
        }
    )
    return keys, cols, extras


def _unpack_infos(packed: tuple) -> list[dict]:
    """The infos of :func:`_pack_infos` again (the arrays are rows of one fresh array each)."""
    keys, cols, extras = packed
    infos = [dict(zip(keys, row)) for row in zip(*cols)]
    for i, extra in extras.items():
        infos[i].update(extra)
    return infos


def _die_with_parent() -> None:
    """Ask the kernel to kill this process when its parent dies (Linux)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def _worker(conn, parent_conn, parent_pid: int, env_id: str, n: int, env_kwargs: dict[str, Any]) -> None:
    """Serve one :class:`_Batch`: one message in, one message out, until close or parent death."""
    _die_with_parent()
    if parent_conn is not None:
        parent_conn.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the parent, which closes us
    try:
        batch = _Batch(env_id, n, env_kwargs)
        conn.send(("ok", None))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", exc))
        return
    while True:
        while not conn.poll(1.0):
            if os.getppid() != parent_pid:  # the parent is gone (pipe EOF may be held open by a sibling)
                return
        try:
            cmd, data = conn.recv()
        except (EOFError, OSError):
            return
        if cmd == "close":
            batch.close()
            conn.send(("ok", None))
            return
        result: Any
        try:
            if cmd == "step":
                obs, rewards, dones, infos, reset_infos = batch.step(data)
                result = (obs, rewards, dones, _pack_infos(infos), reset_infos)
            else:
                result = batch.reset(*data) if cmd == "reset" else batch.call(*data)
            conn.send(("ok", result))
        except Exception as exc:  # noqa: BLE001
            conn.send(("error", exc))


class _Remote:
    """A :class:`_Batch` in a worker process, with the same methods."""

    def __init__(self, ctx, env_id: str, n: int, env_kwargs: dict[str, Any]) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(
            target=_worker,
            args=(child, self.conn if ctx.get_start_method() == "fork" else None, os.getpid(), env_id, n, env_kwargs),
            daemon=True,
        )
        self.proc.start()
        child.close()

    def send(self, cmd: str, data: Any) -> None:
        self.conn.send((cmd, data))

    def receive(self) -> Any:
        try:
            status, result = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"batched env worker {self.proc.pid} died (exit code {self.proc.exitcode})") from None
        if status == "error":
            raise result
        return result

    def close(self) -> None:
        try:
            self.send("close", None)
            self.receive()
        except (OSError, EOFError, RuntimeError):
            pass
        self.proc.join(5)
        if self.proc.is_alive():
            self.proc.terminate()
        self.conn.close()


class ComTraQVecEnv(VecEnv):
    """``n_envs`` ComTraQ episodes as one SB3 ``VecEnv`` (see the module docstring).

    :param n_envs: number of sub-envs
    :param env_id: ``"ComTraQ-v1"`` or ``"ComTraQFull-v1"``
    :param n_processes: how many processes step the sub-envs: this one, and ``n_processes - 1``
        worker processes (1: all in this process)
    :param env_kwargs: the env's arguments (``task``, ``noise``, ``render_mode``, config keys),
        validated before any worker starts
    """

    def __init__(self, n_envs: int, env_id: str = "ComTraQ-v1", n_processes: int = 1, **env_kwargs: Any) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        if (
            isinstance(n_processes, bool)
            or not isinstance(n_processes, (int, np.integer))
            or not 1 <= n_processes <= n_envs
        ):
            raise ValueError(f"n_processes must be an integer in [1, n_envs={n_envs}], got {n_processes!r}")
        self.env_id = env_id
        probe = _Batch(env_id, 1, env_kwargs)  # validates every argument here, before any worker starts
        self._sizes = [len(c) for c in np.array_split(np.arange(n_envs), n_processes)]
        self._offsets = np.cumsum([0, *self._sizes])
        self._remotes: list[_Remote] = []
        if n_processes > 1:  # the workers first: fork before this process builds its own batch
            methods = mp.get_all_start_methods()
            ctx = mp.get_context("fork" if "fork" in methods else "spawn")
            self._remotes = [_Remote(ctx, env_id, n, env_kwargs) for n in self._sizes[1:]]
        try:
            self._local = _Batch(env_id, self._sizes[0], env_kwargs)
            for r in self._remotes:
                r.receive()
        except BaseException:
            for r in self._remotes:
                r.close()
            raise
        self._actions: np.ndarray | None = None
        self._closed = False
        self.num_envs = n_envs  # needed by get_attr("render_mode") in VecEnv.__init__
        super().__init__(n_envs, probe.envs[0].observation_space, probe.envs[0].action_space)

    # -- fan-out over the batches ------------------------------------------------------------------
    def _parts(self) -> list[tuple[Any, slice]]:
        batches: list[Any] = [self._local, *self._remotes]
        return [(b, slice(self._offsets[j], self._offsets[j + 1])) for j, b in enumerate(batches)]

    def _run(self, cmd: str, per_part: list[Any]) -> list[Any]:
        for r, data in zip(self._remotes, per_part[1:]):
            r.send(cmd, data)
        data = per_part[0]  # this process's share, stepped while the workers step theirs
        out = [self._local.step(data) if cmd == "step" else self._local.reset(*data)]
        remote = [r.receive() for r in self._remotes]
        if cmd == "step":
            remote = [
                (obs, rewards, dones, _unpack_infos(infos), reset_infos)
                for obs, rewards, dones, infos, reset_infos in remote
            ]
        return out + remote

    # -- VecEnv API --------------------------------------------------------------------------------
    def reset(self):
        per = [(self._seeds[sl], self._options[sl]) for _, sl in self._parts()]
        out = self._run("reset", per)
        obs = np.concatenate([o for o, _ in out])
        self.reset_infos = [info for _, infos in out for info in infos]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        actions = self._actions.reshape(self.num_envs) if self._actions.size == self.num_envs else self._actions
        out = self._run("step", [actions[sl] for _, sl in self._parts()])
        obs = np.concatenate([o[0] for o in out])
        rewards = np.concatenate([o[1] for o in out])
        dones = np.concatenate([o[2] for o in out])
        infos = [info for o in out for info in o[3]]
        for (_, sl), o in zip(self._parts(), out):
            for i, reset_info in o[4].items():
                self.reset_infos[sl.start + i] = reset_info
        return obs, rewards, dones, infos

    def _call(
        self,
        what: str,
        name: str,
        indices: VecEnvIndices,
        args: tuple = (),
        kwargs: dict | None = None,
        value: Any = None,
    ) -> list[Any]:
        idx = list(self._get_indices(indices))
        for i in idx:
            if not 0 <= i < self.num_envs:
                raise IndexError(f"sub-env index {i} out of range for {self.num_envs} envs")
        parts = self._parts()
        per, order = [], []
        for _, sl in parts:
            local = [i - sl.start for i in idx if sl.start <= i < sl.stop]
            per.append((what, name, local, args, kwargs, value))
            order.append([i for i in idx if sl.start <= i < sl.stop])
        asked = [(r, p, o) for r, p, o in zip(self._remotes, per[1:], order[1:]) if o]  # only the workers
        for r, p, _ in asked:  # that hold one of the indices
            r.send("call", p)
        results = [(order[0], self._local.call(*per[0]))] if order[0] else []
        results += [(o, r.receive()) for r, _, o in asked]
        by_index = {i: v for o, vals in results for i, v in zip(o, vals)}
        return [by_index[i] for i in idx]

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return self._call("env_method", method_name, indices, method_args, method_kwargs)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._call("get_attr", attr_name, indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._call("set_attr", attr_name, indices, value=value)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return self._call("render", "render", None)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._local.close()
        for r in self._remotes:
            r.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def make_comtraq_vec_env(
    n_envs: int, env_id: str = "ComTraQ-v1", seed: int | None = None, n_processes: int = 1, **env_kwargs: Any
) -> ComTraQVecEnv:
    """A batched SB3 VecEnv of ``n_envs`` ComTraQ sub-envs (see :class:`ComTraQVecEnv`).

    :param seed: sub-env ``i`` is seeded with ``seed + i`` at the first ``reset()`` (as SB3's
        ``make_vec_env``); ``None``: fresh entropy
    """
    env = ComTraQVecEnv(n_envs, env_id=env_id, n_processes=n_processes, **env_kwargs)
    if seed is not None:
        env.seed(seed)
    return env
