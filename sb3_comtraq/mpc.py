"""Tracking MPC, the low-level policy of ComTraQ-MPC.

At every step the MPC solves, from the belief mean ``s_0``::

    min  sum_{i=1..H} ||p_i - ref_i||^2
       + sum_{i=0..H-1} w_accel a_i^2 + w_steer delta_i^2
       + sum_{i=0..H-1} w_rate_accel (a_i - a_{i-1})^2 + w_rate_steer (delta_i - delta_{i-1})^2
    s.t. s_{i+1} = A_i s_i + B_i u_i + c_i      (bicycle linearised around a nominal trajectory)
         |a_i| <= accel_max, |delta_i| <= steer_max_rad, 0 <= v_{i+1} <= speed_max

where ``u_{-1}`` is the control applied at the previous step (zero after :meth:`MPC.reset`).
The nominal trajectory is the previous plan shifted by one step (last control repeated), rolled
out from ``s_0`` through the plant model without slip. After a reset there is no plan: the
nominal accelerates toward the speed implied by the reference spacing with zero steering, and the
linearisation is iterated (sequential QP, up to ``first_solve_iterations`` times, until the plan
settles) so that steering becomes effective although the linearised steering gain is zero at rest.

The QP is written in deviations from the nominal trajectory (``du = u - u_nom``,
``dx = s - s_nom``), which keeps its data translation invariant and well scaled. Three backends
solve it (``MPCConfig.backend``):

- ``"fast"``: a persistent ``clarabel.DefaultSolver`` whose sparsity pattern is built once; each
  step only writes numbers into its CSC data and vectors and calls ``update`` then ``solve``.
- ``"cvxpy"``: the same QP built once with cvxpy Parameters (DPP), solved with Clarabel.
- ``"slsqp"``: the paper's released code: ``scipy.optimize.minimize(method="SLSQP")`` over the
  controls with a nonlinear rollout and numerical gradients.

A solver error, a non-optimal status or a non-finite solution never raises: the MPC falls back to
the shifted previous plan (or braking without one) and flags ``MPCResult.failed``.

Speed bounds: with ``v_0`` outside ``[0, speed_max]`` (possible for a belief mean that is not a
plant state) the bounds of ``v_i`` are relaxed to what the acceleration limit can reach from
``v_0``, so the QP stays feasible.

``MPCResult.cost`` is the objective above evaluated at the returned plan: on the linear-model
prediction for the QP backends (their optimal value), on the nonlinear rollout for SLSQP. The MPC
assumes that the control it returns is the one applied (it is ``u_{-1}`` of the next solve).

Limits: each later solve linearises once (real-time iteration), with no trust region. Started
at rest on the reference, the iterated first solve settles in 4..5 linearisations for H <= 20.
With H >= 30 and turns of more than ~90 deg inside the horizon, or a reference far off the
vehicle's reach (e.g. behind it), it may not settle within ``first_solve_iterations`` (the plan is
then the last iterate); the closed loop tracked to ~2 mm up to H = 30 and to 2..22 mm at H = 50 on
arcs of radius 0.3..1 m.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import clarabel
import cvxpy as cp
import numpy as np
import scipy.optimize
import scipy.sparse as sp

from sb3_comtraq.dynamics import CONTROL_DIM, PSI, STATE_DIM, V, X, Y, VehicleParams, linearize, step

__all__ = ["BACKENDS", "MPC", "MPCConfig", "MPCResult", "make_mpc", "rollout"]

BACKENDS = ("fast", "cvxpy", "slsqp")

#: Clarabel settings of the fast backend (cvxpy gets the same tolerances). Chosen by measurement
#: (horizon 10, 2-core machine); see ``sb3_comtraq.bench_mpc``:
#:
#: - ``presolve_enable``, ``chordal_decomposition_enable``, ``input_sparse_dropzeros`` off: with any
#:   of them active Clarabel 0.11 may restructure the problem and then refuses ``update``.
#: - ``equilibrate_enable`` off: ``update`` re-applies the scaling computed at setup (from
#:   placeholder data here) rather than recomputing it; the QP is scaled by construction
#:   (``QP_COST_SCALE``, O(0.01..1) constraint entries) and is slightly faster without it.
#: - ``iterative_refinement_enable`` off: about -20% per solve, and with ``QP_COST_SCALE`` the
#:   solution still agrees to ~1e-5 on the first control with the cvxpy backend (which keeps
#:   Clarabel's defaults apart from the tolerances). Without the cost scaling it does not.
#: - tolerances 1e-9: at 1e-8 the cost of the plan drifts by up to ~1e-4 relative (the last controls
#:   of the plan are weakly determined); 1e-9 costs about one more interior-point iteration.
#: - ``max_step_fraction`` 0.995: 0.6 iterations fewer on average than 0.99, same accuracy.
#: - ``qdldl`` single-threaded: the KKT system is tiny (10 H rows + 6 H columns); threads only add
#:   overhead. ``max_iter`` 50: a solve needs 5..12; more means trouble and triggers the fallback.
CLARABEL_SETTINGS: dict[str, object] = {
    "verbose": False,
    "presolve_enable": False,
    "chordal_decomposition_enable": False,
    "input_sparse_dropzeros": False,
    "equilibrate_enable": False,
    "iterative_refinement_enable": False,
    "direct_solve_method": "qdldl",
    "max_threads": 1,
    "max_iter": 50,
    "max_step_fraction": 0.995,
    "tol_gap_abs": 1e-9,
    "tol_gap_rel": 1e-9,
    "tol_feas": 1e-9,
    "tol_ktratio": 1e-7,
}

#: The QP objective handed to Clarabel is the cost [m^2] times this factor: typical costs are
#: 1e-4..1e-2 m^2 and Clarabel's gap tolerances are absolute below an objective of one.
QP_COST_SCALE = 1e3

#: The iterated first solve stops when no planned control moved more than this [m/s^2 or rad].
SQP_TOL = 1e-3

#: Below this reference speed [m/s] a standing plan is not a stall (the reference stops too).
STALL_MIN_REF_SPEED = 0.02

#: Clarabel statuses accepted as a usable optimum (``AlmostSolved`` met the reduced tolerances).
CLARABEL_OK = ("Solved", "AlmostSolved")
#: cvxpy statuses accepted as a usable optimum.
CVXPY_OK = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


@dataclass(frozen=True)
class MPCConfig:
    """MPC settings. Cost units: the tracking term is in [m^2], so every weight below converts
    its input term to [m^2].

    :param horizon: number of predicted steps ``H``
    :param backend: ``"fast"`` (persistent Clarabel, default), ``"cvxpy"`` or ``"slsqp"``
    :param w_accel: weight on ``a_i^2`` [m^2 / (m/s^2)^2]
    :param w_steer: weight on ``delta_i^2`` [m^2 / rad^2]
    :param w_rate_accel: weight on ``(a_i - a_{i-1})^2`` [m^2 / (m/s^2)^2]
    :param w_rate_steer: weight on ``(delta_i - delta_{i-1})^2`` [m^2 / rad^2]
    :param first_solve_iterations: most linearisations iterated on the first solve after a reset
        (QP backends; it stops once the plan settles, see ``SQP_TOL``); later solves use one
    :param slsqp_max_iter: SLSQP iteration limit
    :param slsqp_ftol: SLSQP stopping tolerance on the cost [m^2]
    """

    horizon: int = 10
    backend: str = "fast"
    w_accel: float = 1e-3
    w_steer: float = 1e-3
    w_rate_accel: float = 1e-3
    w_rate_steer: float = 1e-3
    first_solve_iterations: int = 6
    slsqp_max_iter: int = 100
    slsqp_ftol: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("horizon", "first_solve_iterations", "slsqp_max_iter"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"MPCConfig.{name} must be an integer >= 1, got {value!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"MPCConfig.backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in ("w_accel", "w_steer", "w_rate_accel", "w_rate_steer"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"MPCConfig.{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(self.slsqp_ftol) and self.slsqp_ftol > 0):
            raise ValueError(f"MPCConfig.slsqp_ftol must be a finite number > 0, got {self.slsqp_ftol!r}")


@dataclass
class MPCResult:
    """Outcome of one :meth:`MPC.solve`.

    :param control: first control ``(a, delta)`` [m/s^2, rad], finite and within the input bounds
    :param plan_controls: planned controls, shape (H, 2)
    :param plan_states: states predicted by the backend's model, shape (H+1, 4);
        ``plan_states[0]`` is the input state
    :param cost: objective value of the plan [m^2], finite and >= 0 (the ``r_MPC`` signal)
    :param status: solver status string
    :param failed: True when the solver failed and the fallback control was returned
    :param solve_time_s: wall time of the whole :meth:`MPC.solve` call [s]
    """

    control: np.ndarray
    plan_controls: np.ndarray
    plan_states: np.ndarray
    cost: float
    status: str
    failed: bool
    solve_time_s: float


def rollout(state: np.ndarray, controls: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Slip-free rollout, identical to iterating :func:`sb3_comtraq.dynamics.step`, vectorised.

    :param state: initial state, shape (4,)
    :param controls: shape (H, 2), clipped to the input bounds as ``step`` does
    :return: states, shape (H+1, 4), ``[0]`` being ``state``
    """
    dt, v_max = params.dt_s, params.speed_max
    a = np.minimum(np.maximum(controls[:, 0], -params.accel_max), params.accel_max)  # np.clip is slower
    delta = np.minimum(np.maximum(controls[:, 1], -params.steer_max_rad), params.steer_max_rad)
    h = a.shape[0]
    out = np.empty((STATE_DIM, h + 1))  # filled row by row (contiguous), transposed on return
    out[:, 0] = state
    # cumsum adds left to right, so it reproduces the sequential sums of `step` bit for bit
    v = out[V]
    np.multiply(dt, a, out=v[1:])
    np.cumsum(v, out=v)
    if v.min() < 0.0 or v.max() > v_max:  # speed clipped somewhere: sequential, scalar loop
        dv = dt * a
        v_i = float(state[V])
        for i in range(h):
            v_i = min(max(v_i + float(dv[i]), 0.0), v_max)
            v[i + 1] = v_i
    dtv = dt * v[:-1]
    psi = out[PSI]
    np.divide(dtv * np.tan(delta), params.wheelbase_m, out=psi[1:])
    np.cumsum(psi, out=psi)
    np.multiply(dtv, np.cos(psi[:-1]), out=out[X, 1:])
    np.cumsum(out[X], out=out[X])
    np.multiply(dtv, np.sin(psi[:-1]), out=out[Y, 1:])
    np.cumsum(out[Y], out=out[Y])
    return out.T


@dataclass
class _QPData:
    """One linearised QP, in deviations from the nominal trajectory (all arrays read-only)."""

    x_nom: np.ndarray  # (H+1, 4) nominal states
    u_nom: np.ndarray  # (H, 2) nominal controls
    jac_a: np.ndarray  # (H, 4, 4) A_i
    jac_b: np.ndarray  # (H, 4, 2) B_i
    resid: np.ndarray  # (H, 4) A_i x_i + B_i u_i + c_i - x_{i+1} (nonzero only where speed clipped)
    ref: np.ndarray  # (H, 2)
    u_prev: np.ndarray  # (2,)
    v_lo: np.ndarray  # (H,) speed bounds of v_1..v_H [m/s]
    v_hi: np.ndarray  # (H,)


@dataclass
class _RawSolution:
    """What a backend hook returns: a plan and the solver's verdict."""

    controls: np.ndarray  # (H, 2)
    states: np.ndarray  # (H+1, 4)
    status: str
    ok: bool


class MPC:
    """Tracking MPC from a belief-mean state (see the module docstring for the problem).

    ``solve`` does the bookkeeping (validation, nominal trajectory, fallback, timing); the backend
    does the optimisation in :meth:`_solve_qp`, the hook that tests may monkeypatch.

    :param config: horizon, backend and weights
    :param vehicle: physical parameters (bounds, wheelbase, time step)
    """

    def __init__(self, config: MPCConfig = MPCConfig(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.config = config
        self.vehicle = vehicle
        h = config.horizon
        self._u_max = np.array([vehicle.accel_max, vehicle.steer_max_rad])
        self._w_input = np.array([config.w_accel, config.w_steer])
        self._w_rate = np.array([config.w_rate_accel, config.w_rate_steer])
        self._reach = vehicle.dt_s * vehicle.accel_max * np.arange(1, h + 1)  # speed reach of v_1..v_H
        if config.backend == "fast":
            self._backend: _Backend = _FastQP(config, vehicle)
        elif config.backend == "cvxpy":
            self._backend = _CvxpyQP(config, vehicle)
        else:
            self._backend = _SlsqpNLP(config, vehicle, self._objective)
        self._plan: np.ndarray | None = None
        self._u_prev = np.zeros(CONTROL_DIM)

    @property
    def backend(self) -> str:
        """Name of the backend solving the problem."""
        return self.config.backend

    @property
    def problem(self) -> cp.Problem | None:
        """The cvxpy ``Problem`` built once at construction (``"cvxpy"`` backend), else None."""
        return getattr(self._backend, "problem", None)

    def reset(self) -> None:
        """Forget the previous plan and the previous control (start of an episode)."""
        self._plan = None
        self._u_prev = np.zeros(CONTROL_DIM)

    def solve(self, state: np.ndarray, ref: np.ndarray) -> MPCResult:
        """Plan from ``state`` and return the first control.

        :param state: belief mean ``(x, y, v, psi)``, shape (4,)
        :param ref: target positions of the predicted states 1..H, shape (H, 2) [m]
        :return: the plan; never raises on solver failure (``failed`` flags the fallback)
        """
        t0 = time.perf_counter()
        state, ref = self._validate(state, ref)
        v_lo = np.minimum(0.0, state[V] + self._reach)
        v_hi = np.maximum(self.vehicle.speed_max, state[V] - self._reach)
        first = self._plan is None
        u_nom = None if first else np.concatenate((self._plan[1:], self._plan[-1:]))
        # A plan that stands still while the reference moves on is a trap of the linearisation:
        # at v = 0 steering has no effect, so the QP cannot find the turn that gets it going
        # again. Re-seed such a plan like a first solve (accelerate toward the reference speed).
        reseed = first or self._stalled(state, u_nom, ref)
        if reseed:
            u_nom = self._initial_nominal(state, ref)
        n_iter = self.config.first_solve_iterations if reseed and self._backend.iterate_first else 1
        try:
            for it in range(n_iter):
                qp = self._linearise(state, u_nom, ref, v_lo, v_hi)
                sol = self._solve_qp(qp)
                ok = sol.ok and math.isfinite(float(np.sum(sol.controls)) + float(np.sum(sol.states)))
                if not ok:
                    break
                if it + 1 < n_iter:  # sequential QP: relinearise around the new plan, until it settles
                    u_new = np.minimum(np.maximum(sol.controls, -self._u_max), self._u_max)
                    if np.abs(u_new - u_nom).max() < SQP_TOL:
                        break
                    u_nom = u_new
            status = sol.status
        except Exception as exc:  # noqa: BLE001 - a solver problem must never end an episode
            ok, status = False, f"error: {type(exc).__name__}: {exc}"
        if ok:
            controls = np.minimum(np.maximum(sol.controls, -self._u_max), self._u_max)
            states = sol.states
            self._plan = controls
        else:
            controls = self._fallback_plan(first)
            states = rollout(state, controls, self.vehicle)
            self._plan = None if first else controls
        cost = self._objective(states, controls, ref, self._u_prev)
        if not math.isfinite(cost):  # plan and ref are finite: only an overflow gets here
            cost = float(np.finfo(float).max)
        control = controls[0].copy()
        self._u_prev = control
        return MPCResult(control, controls, states, cost, status, not ok, time.perf_counter() - t0)

    # ---- hooks ---------------------------------------------------------------------------------

    def _solve_qp(self, qp: _QPData) -> _RawSolution:
        """Raw solver call (the part tests monkeypatch to force a failure)."""
        return self._backend.solve(qp)

    # ---- helpers -------------------------------------------------------------------------------

    def _validate(self, state: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = self.config.horizon
        state = np.asarray(state, dtype=float)
        ref = np.asarray(ref, dtype=float)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"state must have shape (4,) = (x, y, v, psi), got shape {state.shape}")
        if not np.isfinite(state).all():
            raise ValueError(f"state must be finite, got {state}")
        if ref.shape != (h, 2):
            raise ValueError(f"ref must have shape (horizon, 2) = ({h}, 2), got shape {ref.shape}")
        if not np.isfinite(ref).all():
            raise ValueError("ref must be finite (pad past the end of the reference with the goal)")
        return state, ref

    def _reference_speed(self, state: np.ndarray, ref: np.ndarray) -> float:
        """Mean speed [m/s] the reference window asks for, capped at the vehicle's maximum."""
        pts = np.vstack((state[:2], ref))
        return min(float(np.mean(np.linalg.norm(np.diff(pts, axis=0), axis=1))) / self.vehicle.dt_s, self.vehicle.speed_max)

    def _stalled(self, state: np.ndarray, u_nom: np.ndarray, ref: np.ndarray) -> bool:
        """True when the nominal plan stays below a quarter of the reference speed."""
        v_max = float(state[V]) + self.vehicle.dt_s * float(np.max(np.cumsum(u_nom[:, 0])))
        if v_max >= 0.25 * self.vehicle.speed_max:
            return False  # moving: no need to look at the reference
        v_ref = self._reference_speed(state, ref)
        return v_ref >= STALL_MIN_REF_SPEED and v_max < 0.25 * v_ref  # a stopping reference is no stall

    def _initial_nominal(self, state: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Nominal controls without a plan: accelerate toward the reference speed, no steering."""
        veh = self.vehicle
        v_ref = self._reference_speed(state, ref)
        reach = np.concatenate(([0.0], self._reach))
        v = state[V] + np.clip(v_ref - state[V], -reach, reach)
        u = np.zeros((self.config.horizon, CONTROL_DIM))
        u[:, 0] = np.clip(np.diff(v) / veh.dt_s, -veh.accel_max, veh.accel_max)
        return u

    def _fallback_plan(self, first: bool) -> np.ndarray:
        """Shifted previous plan, or braking straight when there is none."""
        if first:
            u = np.zeros((self.config.horizon, CONTROL_DIM))
            u[:, 0] = -self.vehicle.accel_max
            return u
        return np.concatenate((self._plan[1:], self._plan[-1:]))

    def _linearise(
        self, state: np.ndarray, u_nom: np.ndarray, ref: np.ndarray, v_lo: np.ndarray, v_hi: np.ndarray
    ) -> _QPData:
        x_nom = rollout(state, u_nom, self.vehicle)
        jac_a, jac_b, _ = linearize(x_nom[:-1], u_nom, self.vehicle)
        # f(x_i, u_i) - x_{i+1} of the unclipped model: x, y, psi of the rollout are f exactly;
        # the speed differs where the rollout clipped it
        resid = np.zeros((self.config.horizon, STATE_DIM))
        resid[:, V] = x_nom[:-1, V] + self.vehicle.dt_s * u_nom[:, 0] - x_nom[1:, V]
        return _QPData(x_nom, u_nom, jac_a, jac_b, resid, ref, self._u_prev, v_lo, v_hi)

    def _objective(self, states: np.ndarray, controls: np.ndarray, ref: np.ndarray, u_prev: np.ndarray) -> float:
        """Cost of a plan [m^2]: tracking + input + input-rate terms."""
        err = (states[1:, :2] - ref).ravel()
        rate = np.empty_like(controls)
        np.subtract(controls[0], u_prev, out=rate[0])
        np.subtract(controls[1:], controls[:-1], out=rate[1:])
        inputs = np.einsum("hc,hc,c->", controls, controls, self._w_input)
        return float(err @ err + inputs + np.einsum("hc,hc,c->", rate, rate, self._w_rate))


def make_mpc(config: MPCConfig = MPCConfig(), vehicle: VehicleParams = VehicleParams()) -> MPC:
    """Factory, kept for symmetry with the other components: ``MPC`` dispatches on the backend.

    :param config: MPC settings
    :param vehicle: physical parameters
    """
    return MPC(config, vehicle)


# ---- backends ------------------------------------------------------------------------------------


class _Backend:
    """Interface of a backend: ``solve(qp) -> _RawSolution``."""

    #: whether the first solve after a reset iterates the linearisation
    iterate_first = True

    def solve(self, qp: _QPData) -> _RawSolution:  # pragma: no cover - interface
        raise NotImplementedError


def _input_gradient(u_nom: np.ndarray, u_prev: np.ndarray, w_input: np.ndarray, w_rate: np.ndarray) -> np.ndarray:
    """Gradient at ``du = 0`` of the input and rate terms, shape (H, 2).

    With the difference operator ``D`` (``(D u)_0 = u_0``, ``(D u)_i = u_i - u_{i-1}``) the rate
    term is ``w_rate ||D u - e_0 u_prev||^2``, of gradient ``2 w_rate D^T (D u - e_0 u_prev)``.
    """
    rate = np.empty_like(u_nom)
    np.subtract(u_nom[0], u_prev, out=rate[0])
    np.subtract(u_nom[1:], u_nom[:-1], out=rate[1:])
    rate[:-1] -= rate[1:]  # D^T y: y_i - y_{i+1}
    return 2.0 * (w_rate * rate + w_input * u_nom)


class _FastQP(_Backend):
    """The QP written straight into a persistent ``clarabel.DefaultSolver``.

    Variables, stage-interleaved: ``z = [du_0, dx_1, du_1, dx_2, ...]`` (6 per stage).
    Rows: 4H dynamics equalities (zero cone), then 6H inequalities (non-negative cone):
    ``du <= u_max - u_nom``, ``-du <= u_max + u_nom``, ``dv <= v_hi - v_nom``,
    ``-dv <= v_nom - v_lo``. ``P`` is constant; only the Jacobian entries of ``A``, ``q`` and ``b``
    change, written through index arrays precomputed into the CSC data.
    """

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        self.config, self.vehicle = config, vehicle
        h = config.horizon
        self.h = h
        self.w_input = np.array([config.w_accel, config.w_steer])
        self.w_rate = np.array([config.w_rate_accel, config.w_rate_steer])
        self.u_max = np.array([vehicle.accel_max, vehicle.steer_max_rad])
        self.n = 6 * h
        stage = 6 * np.arange(h)
        iu = stage[:, None] + np.arange(2)  # (H, 2) column of du_i
        ix = stage[:, None] + 2 + np.arange(4)  # (H, 4) column of dx_{i+1}
        self.iu, self.ix = iu, ix
        row = 4 * np.arange(h)[:, None] + np.arange(4)  # (H, 4) dynamics row of x_{i+1}

        rows, cols, vals, kinds = [], [], [], []

        def add(r: np.ndarray, c: np.ndarray, v: float | np.ndarray, kind: int) -> None:
            r, c = np.broadcast_arrays(np.ravel(r), np.ravel(c))
            rows.append(r)
            cols.append(c)
            vals.append(np.broadcast_to(v, r.shape).astype(float))
            kinds.append(np.full(r.shape, kind))

        # kind 0: constant; kinds 1..6: varying Jacobian entries, in stage order
        add(row, ix, 1.0, 0)  # + dx_{i+1}
        add(row[1:], ix[:-1], -1.0, 0)  # - dx_i (diagonal of A_i)
        add(row[:, V], iu[:, 0], -vehicle.dt_s, 0)  # - B_i[V, a]
        add(row[1:, X], ix[:-1, V], -0.1, 1)  # - A_i[X, V]
        add(row[1:, X], ix[:-1, PSI], -0.01, 2)  # - A_i[X, PSI]
        add(row[1:, Y], ix[:-1, V], -0.1, 3)  # - A_i[Y, V]
        add(row[1:, Y], ix[:-1, PSI], 0.01, 4)  # - A_i[Y, PSI]
        add(row[1:, PSI], ix[:-1, V], -0.3, 5)  # - A_i[PSI, V]
        add(row[:, PSI], iu[:, 1], -0.2, 6)  # - B_i[PSI, delta]
        m_eq = 4 * h
        add(m_eq + np.arange(2 * h), iu.ravel(), 1.0, 0)  # du <= u_max - u_nom
        add(m_eq + 2 * h + np.arange(2 * h), iu.ravel(), -1.0, 0)  # -du <= u_max + u_nom
        add(m_eq + 4 * h + np.arange(h), ix[:, V], 1.0, 0)  # dv <= v_hi - v_nom
        add(m_eq + 5 * h + np.arange(h), ix[:, V], -1.0, 0)  # -dv <= v_nom - v_lo
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        vals, kinds = np.concatenate(vals), np.concatenate(kinds)
        self.m = 10 * h
        # tag each COO entry with its id to find where it lands in the CSC data
        tagged = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=(self.m, self.n))
        tagged.sort_indices()
        coo_of_csc = tagged.data.astype(int) - 1
        if coo_of_csc.size != rows.size:
            raise RuntimeError("MPC constraint pattern has duplicate entries")  # programming error
        csc_of_coo = np.empty_like(coo_of_csc)
        csc_of_coo[coo_of_csc] = np.arange(coo_of_csc.size)
        self.a_data = vals[coo_of_csc]
        self.a_indices, self.a_indptr = tagged.indices.copy(), tagged.indptr.copy()
        # CSC positions of the varying entries, kind by kind (1..6), stage by stage
        self.a_var_pos = np.concatenate([csc_of_coo[kinds == k] for k in range(1, 7)]).tolist()
        self.a_var = np.empty(len(self.a_var_pos))

        # constant P (upper triangle): 2 on positions, 2 (W + R D^T D) on inputs
        p_rows = [ix[:, X], ix[:, Y]]
        p_vals = [np.full(h, 2.0), np.full(h, 2.0)]
        p_cols = [ix[:, X], ix[:, Y]]
        dtd_diag = np.full(h, 2.0)
        dtd_diag[-1] = 1.0
        for c in range(2):
            p_rows += [iu[:, c], iu[:-1, c]]
            p_cols += [iu[:, c], iu[1:, c]]
            p_vals += [2.0 * (self.w_input[c] + self.w_rate[c] * dtd_diag), np.full(h - 1, -2.0 * self.w_rate[c])]
        self.p_mat = sp.csc_matrix(
            (QP_COST_SCALE * np.concatenate(p_vals), (np.concatenate(p_rows), np.concatenate(p_cols))),
            shape=(self.n, self.n),
        )
        self.q = np.zeros(self.n)
        self.q_stage = self.q.reshape(h, 6)
        self.b = np.zeros(self.m)
        self.b[m_eq : m_eq + 4 * h] = np.tile(self.u_max, 2 * h)  # placeholder: u_nom = 0
        self.b[m_eq + 4 * h : m_eq + 5 * h] = vehicle.speed_max / 2
        self.b[m_eq + 5 * h :] = vehicle.speed_max / 2
        self.m_eq = m_eq
        self.cones = [clarabel.ZeroConeT(m_eq), clarabel.NonnegativeConeT(6 * h)]
        self.settings = clarabel.DefaultSettings()
        for key, value in CLARABEL_SETTINGS.items():
            setattr(self.settings, key, value)
        a_mat = sp.csc_matrix((self.a_data, self.a_indices, self.a_indptr), shape=(self.m, self.n))
        self.solver = clarabel.DefaultSolver(self.p_mat, self.q, a_mat, self.b, self.cones, self.settings)
        if not self.solver.is_data_update_allowed():
            raise RuntimeError("Clarabel refuses data updates; check CLARABEL_SETTINGS")  # programming error

    def __reduce__(self) -> tuple:
        # the Clarabel solver does not pickle; it holds no state between solves, so rebuild it
        return (_FastQP, (self.config, self.vehicle))

    def solve(self, qp: _QPData) -> _RawSolution:
        h, m_eq = self.h, self.m_eq
        ja, jb = qp.jac_a, qp.jac_b
        a_var, h1 = self.a_var, h - 1  # the varying entries of A, kind by kind, stage by stage
        np.negative(ja[1:, X, V], out=a_var[:h1])
        np.negative(ja[1:, X, PSI], out=a_var[h1 : 2 * h1])
        np.negative(ja[1:, Y, V], out=a_var[2 * h1 : 3 * h1])
        np.negative(ja[1:, Y, PSI], out=a_var[3 * h1 : 4 * h1])
        np.negative(ja[1:, PSI, V], out=a_var[4 * h1 : 5 * h1])
        np.negative(jb[:, PSI, 1], out=a_var[5 * h1 :])
        q_stage = self.q_stage  # view of q, one row of 6 per stage
        np.subtract(qp.x_nom[1:, :2], qp.ref, out=q_stage[:, 2:4])
        q_stage[:, 2:4] *= 2.0
        q_stage[:, :2] = _input_gradient(qp.u_nom, qp.u_prev, self.w_input, self.w_rate)
        self.q *= QP_COST_SCALE
        b = self.b
        b[:m_eq] = qp.resid.ravel()
        np.subtract(self.u_max, qp.u_nom, out=b[m_eq : m_eq + 2 * h].reshape(h, 2))
        np.add(self.u_max, qp.u_nom, out=b[m_eq + 2 * h : m_eq + 4 * h].reshape(h, 2))
        v_nom = qp.x_nom[1:, V]
        np.subtract(qp.v_hi, v_nom, out=b[m_eq + 4 * h : m_eq + 5 * h])
        np.subtract(v_nom, qp.v_lo, out=b[m_eq + 5 * h :])
        # lists convert to Clarabel's Vec<f64> twice as fast as numpy arrays
        self.solver.update(A=(self.a_var_pos, a_var.tolist()), q=self.q.tolist(), b=b.tolist())
        sol = self.solver.solve()
        status = str(sol.status)
        z = np.asarray(sol.x).reshape(h, 6)
        states = qp.x_nom.copy()
        states[1:] += z[:, 2:]
        return _RawSolution(qp.u_nom + z[:, :2], states, status, status in CLARABEL_OK)


class _CvxpyQP(_Backend):
    """The same QP built once with cvxpy Parameters (DPP) and solved with Clarabel."""

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        h, dt = config.horizon, vehicle.dt_s
        u_max = np.array([vehicle.accel_max, vehicle.steer_max_rad])
        dx = cp.Variable((STATE_DIM, h + 1), name="dx")
        du = cp.Variable((CONTROL_DIM, h), name="du")
        self.p = {
            "a_xv": cp.Parameter(h, name="a_xv"),
            "a_xpsi": cp.Parameter(h, name="a_xpsi"),
            "a_yv": cp.Parameter(h, name="a_yv"),
            "a_ypsi": cp.Parameter(h, name="a_ypsi"),
            "a_psiv": cp.Parameter(h, name="a_psiv"),
            "b_psid": cp.Parameter(h, name="b_psid"),
            "resid": cp.Parameter((STATE_DIM, h), name="resid"),
            "e_nom": cp.Parameter((2, h), name="e_nom"),  # p_nom - ref
            "u_nom": cp.Parameter((CONTROL_DIM, h), name="u_nom"),
            "rate_nom": cp.Parameter((CONTROL_DIM, h), name="rate_nom"),  # D u_nom - e_0 u_prev
            "v_nom": cp.Parameter(h, name="v_nom"),
            "v_lo": cp.Parameter(h, name="v_lo"),
            "v_hi": cp.Parameter(h, name="v_hi"),
        }
        p = self.p
        cur, nxt = dx[:, :h], dx[:, 1:]
        cons = [
            dx[:, 0] == 0,
            nxt[X] == cur[X] + cp.multiply(p["a_xv"], cur[V]) + cp.multiply(p["a_xpsi"], cur[PSI]) + p["resid"][X],
            nxt[Y] == cur[Y] + cp.multiply(p["a_yv"], cur[V]) + cp.multiply(p["a_ypsi"], cur[PSI]) + p["resid"][Y],
            nxt[V] == cur[V] + dt * du[0] + p["resid"][V],
            nxt[PSI] == cur[PSI] + cp.multiply(p["a_psiv"], cur[V]) + cp.multiply(p["b_psid"], du[1]) + p["resid"][PSI],
        ]
        u = p["u_nom"] + du
        cons += [u[0] <= u_max[0], u[0] >= -u_max[0], u[1] <= u_max[1], u[1] >= -u_max[1]]
        cons += [p["v_nom"] + nxt[V] <= p["v_hi"], p["v_nom"] + nxt[V] >= p["v_lo"]]
        # D du (the rate of the deviations)
        d_du = cp.reshape(du[:, 0], (CONTROL_DIM, 1), order="F")
        if h > 1:
            d_du = cp.hstack([d_du, du[:, 1:] - du[:, :-1]])
        # cost(nominal + deviation) - cost(nominal), expanded as in the fast backend: the constant
        # cost(nominal) stays out of the solver, whose relative gap tolerance then bites equally
        dp = nxt[:2]
        cost = cp.sum_squares(dp) + 2 * cp.sum(cp.multiply(p["e_nom"], dp))
        for c, (w, wr) in enumerate(((config.w_accel, config.w_rate_accel), (config.w_steer, config.w_rate_steer))):
            cost = cost + w * (cp.sum_squares(du[c]) + 2 * cp.sum(cp.multiply(p["u_nom"][c], du[c])))
            cost = cost + wr * (cp.sum_squares(d_du[c]) + 2 * cp.sum(cp.multiply(p["rate_nom"][c], d_du[c])))
        self.problem = cp.Problem(cp.Minimize(QP_COST_SCALE * cost), cons)
        self.dx, self.du = dx, du
        self.solver_opts = {k: v for k, v in CLARABEL_SETTINGS.items() if k.startswith("tol_") or k == "max_iter"}

    def solve(self, qp: _QPData) -> _RawSolution:
        p, ja, jb = self.p, qp.jac_a, qp.jac_b
        p["a_xv"].value = ja[:, X, V]
        p["a_xpsi"].value = ja[:, X, PSI]
        p["a_yv"].value = ja[:, Y, V]
        p["a_ypsi"].value = ja[:, Y, PSI]
        p["a_psiv"].value = ja[:, PSI, V]
        p["b_psid"].value = jb[:, PSI, 1]
        p["resid"].value = qp.resid.T
        p["e_nom"].value = (qp.x_nom[1:, :2] - qp.ref).T
        p["u_nom"].value = qp.u_nom.T
        rate = np.diff(np.vstack((qp.u_prev, qp.u_nom)), axis=0)
        p["rate_nom"].value = rate.T
        p["v_nom"].value = qp.x_nom[1:, V]
        p["v_lo"].value = qp.v_lo
        p["v_hi"].value = qp.v_hi
        self.problem.solve(solver=cp.CLARABEL, **self.solver_opts)
        status = str(self.problem.status)
        ok = status in CVXPY_OK and self.du.value is not None
        if not ok:
            return _RawSolution(qp.u_nom, qp.x_nom, status, False)
        states = qp.x_nom.copy()
        states[1:] += self.dx.value[:, 1:].T  # dx_0 = 0 up to the solver's tolerance: keep s_0 exact
        return _RawSolution(qp.u_nom + self.du.value.T, states, status, True)


class _SlsqpNLP(_Backend):
    """The paper's released code: SLSQP over the controls, nonlinear rollout, numerical gradients.

    The speed bounds act on the unclipped speeds ``v_0 + dt * cumsum(a)`` (the plant clips the
    speed, which would make the constraint vacuous).
    """

    iterate_first = False  # nonlinear already; the nominal is only the initial guess

    def __init__(self, config: MPCConfig, vehicle: VehicleParams, objective: Callable[..., float]) -> None:
        self.config, self.vehicle, self.objective = config, vehicle, objective
        h = config.horizon
        self.bounds = [(-vehicle.accel_max, vehicle.accel_max), (-vehicle.steer_max_rad, vehicle.steer_max_rad)] * h

    def _rollout(self, state: np.ndarray, controls: np.ndarray) -> np.ndarray:
        states = np.empty((controls.shape[0] + 1, STATE_DIM))
        states[0] = state
        for i, u in enumerate(controls):  # as the paper's code: one model step at a time
            states[i + 1] = step(states[i], u, 0.0, self.vehicle)
        return states

    def solve(self, qp: _QPData) -> _RawSolution:
        h, dt = self.config.horizon, self.vehicle.dt_s
        state = qp.x_nom[0]

        def cost(z: np.ndarray) -> float:
            u = z.reshape(h, CONTROL_DIM)
            return self.objective(self._rollout(state, u), u, qp.ref, qp.u_prev)

        def speed_margin(z: np.ndarray) -> np.ndarray:
            v = state[V] + dt * np.cumsum(z[0::2])
            return np.concatenate((qp.v_hi - v, v - qp.v_lo))

        res = scipy.optimize.minimize(
            cost,
            qp.u_nom.ravel(),
            method="SLSQP",
            bounds=self.bounds,
            constraints=[{"type": "ineq", "fun": speed_margin}],
            options={"maxiter": self.config.slsqp_max_iter, "ftol": self.config.slsqp_ftol},
        )
        controls = np.asarray(res.x, dtype=float).reshape(h, CONTROL_DIM)
        return _RawSolution(controls, self._rollout(state, controls), str(res.message), bool(res.success))
