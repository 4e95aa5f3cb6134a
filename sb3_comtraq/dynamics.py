"""Plant model: the rear-axle kinematic bicycle of the paper's code (Polack et al. 2017).

State ``s = (x, y, v, psi)`` [m, m, m/s, rad]; control ``u = (a, delta)`` [m/s^2, rad].
Every function here is vectorised: a leading batch axis (particles, horizon steps) is allowed
on states and controls, so the plant, the particle filter and the MPC share one model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import overload

import numpy as np

X, Y, V, PSI = 0, 1, 2, 3
STATE_DIM = 4
CONTROL_DIM = 2


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters (TurtleBot Burger defaults of the paper).

    :param dt_s: time step [s]
    :param wheelbase_m: rear-axle to front-axle distance [m]
    :param accel_max: acceleration bound, symmetric [m/s^2]
    :param steer_max_rad: steering bound, symmetric [rad]
    :param speed_max: speed upper bound; the lower bound is 0 (no reversing) [m/s]
    """

    dt_s: float = 0.2
    wheelbase_m: float = 0.138
    accel_max: float = 0.2
    steer_max_rad: float = float(np.deg2rad(60.0))
    speed_max: float = 0.22

    @property
    def max_curvature(self) -> float:
        """Tightest curvature the vehicle can drive [1/m]."""
        return float(np.tan(self.steer_max_rad) / self.wheelbase_m)

    @property
    def max_step_length_m(self) -> float:
        """Longest distance covered in one step at top speed [m]."""
        return self.speed_max * self.dt_s


@overload
def wrap_angle(angle: float) -> float: ...
@overload
def wrap_angle(angle: np.ndarray) -> np.ndarray: ...
def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def step(
    states: np.ndarray,
    u: np.ndarray,
    slip_rad: np.ndarray | float,
    params: VehicleParams,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """One discrete step of the bicycle; ``slip_rad`` is added to the heading.

    :param states: shape (..., 4)
    :param u: one control for every state, shape (2,); clipped to the input bounds
    :param slip_rad: heading disturbance, scalar or shape (...)
    :param out: array of the states' shape to write into; ``out=states`` steps in place
    :return: next states (``out`` if given); speed clipped to [0, speed_max]
    """
    u = np.asarray(u, dtype=float)
    if u.shape != (CONTROL_DIM,):
        raise ValueError(f"u must be one control (a, delta) of shape (2,), got shape {u.shape}")
    if states.ndim == 1 and out is None and np.ndim(slip_rad) == 0:
        return _step_one(states, u, float(slip_rad), params)
    # one control for every state (the particles): scalar arithmetic on the control
    a = min(max(float(u[0]), -params.accel_max), params.accel_max)
    delta = min(max(float(u[1]), -params.steer_max_rad), params.steer_max_rad)
    if out is None:
        out = np.array(states, dtype=float)
    elif out is not states:
        out[...] = states
    _advance(out[..., X], out[..., Y], out[..., V], out[..., PSI], a, float(np.tan(delta)), slip_rad, params)
    return out


def step_batch(
    states: np.ndarray,
    u: np.ndarray,
    slip_rad: np.ndarray,
    params: VehicleParams,
    trig: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Step ``N`` groups of states in place, each group under its own control.

    The batched simulator's one kernel: the plants (``M = 1``) and the particle clouds
    (``M = n_particles``) of ``N`` episodes.

    :param states: shape (N, 4, M), stepped in place (each state dimension contiguous)
    :param u: one control per group, shape (N, 2); clipped to the input bounds
    :param slip_rad: heading disturbance, shape (N, M)
    :param trig: ``(cos psi, sin psi)`` of the current headings, (N, M) each, if already known
    """
    a, tan_d = control_terms(u, params)
    _advance(states[:, X], states[:, Y], states[:, V], states[:, PSI], a, tan_d, slip_rad, params, trig)


def control_terms(u: np.ndarray, params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """The clipped acceleration and ``tan`` of the clipped steering of ``N`` controls, (N, 1)
    each, as :func:`step_batch` uses them (``np.minimum`` / ``np.maximum``: the same numbers as
    ``np.clip``, without its Python wrapper's ~5 us per call)."""
    a = np.minimum(np.maximum(u[:, 0], -params.accel_max), params.accel_max)[:, None]
    tan_d = np.tan(np.minimum(np.maximum(u[:, 1], -params.steer_max_rad), params.steer_max_rad))[:, None]
    return a, tan_d


def _advance(
    x: np.ndarray, y: np.ndarray, v: np.ndarray, psi: np.ndarray, a, tan_d, slip_rad, params: VehicleParams, trig=None
) -> None:
    """The bicycle step on views of the state arrays, in place, in an order that reads every
    old value before it is overwritten."""
    cos_p, sin_p = (np.cos(psi), np.sin(psi)) if trig is None else trig
    dist = params.dt_s * v
    x += dist * cos_p
    y += dist * sin_p
    psi += dist * tan_d / params.wheelbase_m
    psi += slip_rad
    v += params.dt_s * a
    np.minimum(np.maximum(v, 0.0, out=v), params.speed_max, out=v)


def _step_one(state: np.ndarray, u: np.ndarray, slip_rad: float, params: VehicleParams) -> np.ndarray:
    """:func:`step` for one state (the plant): the same arithmetic in Python floats, which is
    several times faster than numpy on four numbers (a test checks both paths agree)."""
    a = min(max(float(u[0]), -params.accel_max), params.accel_max)
    delta = min(max(float(u[1]), -params.steer_max_rad), params.steer_max_rad)
    x, y, v, psi = (float(c) for c in state)
    dist = params.dt_s * v
    return np.array(
        [
            x + dist * math.cos(psi),
            y + dist * math.sin(psi),
            min(max(v + params.dt_s * a, 0.0), params.speed_max),
            psi + dist * math.tan(delta) / params.wheelbase_m + slip_rad,
        ]
    )


def linearize(states: np.ndarray, u: np.ndarray, params: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of the noise-free, unclipped step around ``(states, u)``.

    ``s' ~= A s + B u + c`` with ``c = f(s0, u0) - A s0 - B u0``.

    :param states: shape (H, 4)
    :param u: shape (H, 2)
    :return: ``A`` (H, 4, 4), ``B`` (H, 4, 2), ``c`` (H, 4)
    """
    states = np.atleast_2d(states)
    u = np.atleast_2d(u)
    h = states.shape[0]
    dt, wb = params.dt_s, params.wheelbase_m
    v, psi = states[:, V], states[:, PSI]
    a, delta = u[:, 0], u[:, 1]
    cos_p, sin_p, tan_d = np.cos(psi), np.sin(psi), np.tan(delta)
    A = np.zeros((h, STATE_DIM, STATE_DIM))
    A[:, X, X] = A[:, Y, Y] = A[:, V, V] = A[:, PSI, PSI] = 1.0
    A[:, X, V] = dt * cos_p
    A[:, X, PSI] = -dt * v * sin_p
    A[:, Y, V] = dt * sin_p
    A[:, Y, PSI] = dt * v * cos_p
    A[:, PSI, V] = dt * tan_d / wb
    B = np.zeros((h, STATE_DIM, CONTROL_DIM))
    B[:, V, 0] = dt
    B[:, PSI, 1] = dt * v / (wb * np.cos(delta) ** 2)
    f0 = np.empty((h, STATE_DIM))
    f0[:, X] = states[:, X] + dt * v * cos_p
    f0[:, Y] = states[:, Y] + dt * v * sin_p
    f0[:, V] = v + dt * a
    f0[:, PSI] = psi + dt * v * tan_d / wb
    c = f0 - np.einsum("hij,hj->hi", A, states) - np.einsum("hij,hj->hi", B, u)
    return A, B, c
