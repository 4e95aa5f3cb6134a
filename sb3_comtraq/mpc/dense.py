"""Dense backends: the QP condensed onto the controls, solved by a dense QP solver.

The deviation dynamics (``dx_0 = 0``; only these Jacobian entries are neither 0 nor 1)::

    dv_{i+1}   = dv_i + dt da_i + r_i                  (r_i: speed residual of a clipped rollout)
    dpsi_{i+1} = dpsi_i + apv_i dv_i + bpd_i ddelta_i
    dx_{i+1}   = dx_i + axv_i dv_i + axp_i dpsi_i
    dy_{i+1}   = dy_i + ayv_i dv_i + ayp_i dpsi_i

are linear in ``z = [da_0, ddelta_0, da_1, ...]`` (2H numbers, stage-interleaved), so every
predicted state is ``M_k z + m_k``. :func:`condense` builds ``M`` (k, 4, H+1, 2H) of all ``k``
rows at once: the speed rows are constant, the heading, x and y rows are one cumulative sum over
the stages each (the sums over ``i < k`` above, as products with a triangular matrix); ``m`` is
nonzero only where a rollout clipped the speed. The QP in ``z``::

    min  ||G z + e||^2 + (input and rate terms)     G, e: the position rows of M, m minus ref
    s.t. -u_max - u_nom <= z <= u_max - u_nom       (simple bounds)
         v_lo - v_nom - m_v <= S z <= v_hi - v_nom - m_v   (S = dt * lower-triangular: constant)

has 2H variables, 2H simple bounds and H general constraints. Its Hessian ``2 (G^T G + R)`` is
positive definite when each input has a positive weight (``MPCConfig`` checks it): ``R`` is
``w I + w_rate D^T D`` per input, ``D`` the (invertible) difference operator.

Solvers: DAQP (dual active set, one ``daqp.Model`` per row, reused across solves: the default),
ProxQP (``proxsuite``, dense) and PIQP (dense), the last two when installed. The rows are solved
one after the other; the plan states are ``x_nom + M z + m`` (the linear prediction, as the
sparse backends return).

Measured (``python -m sb3_comtraq.bench_mpc``, H = 10, shared 2-core machine, same run): the
whole ``MPC.solve`` with DAQP takes about half the time of the sparse Clarabel path; ProxQP and
PIQP agree as well but their solves are slower (tens of microseconds against DAQP's few, which
warm-starts from the previous active set). Most of the remaining time is numpy call overhead
(about 90 calls of 0.5..1.5 us on arrays of a few hundred numbers), which :class:`MPCBatch`
shares between its rows.
"""

from __future__ import annotations

import numpy as np

from sb3_comtraq.dynamics import PSI, V, VehicleParams, X, Y
from sb3_comtraq.mpc._qp import Backend, QPBatch, RawBatch, error_status
from sb3_comtraq.mpc.config import MPCConfig

__all__ = ["DaqpQP", "DenseQP", "PiqpQP", "ProxQP", "condense"]

#: DAQP exit flags of a usable optimum (1: optimal; 2: optimal with soft constraints violated,
#: which cannot happen here: no constraint is soft).
DAQP_OK = (1, 2)


class DenseQP(Backend):
    """Condensing shared by the dense solvers; subclasses solve one row (``solve_row``).

    The QP handed to the solvers is the cost halved: ``0.5 z^T (2 H_J) z + ...`` with
    ``H_J = G^T G + R`` and gradient ``G^T e + R u_nom - w_rate e_0 u_prev``.

    :param config: horizon and weights
    :param vehicle: bounds and time step
    """

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        self.config, self.vehicle = config, vehicle
        h = config.horizon
        self.h = h
        u_max = np.tile([vehicle.accel_max, vehicle.steer_max_rad], h)
        self.u_box = np.stack((-u_max, u_max))[:, None, :]  # (2, 1, 2H) lower, upper
        # speed rows of M: dv_k = dt * sum_{j<k} da_j (constant)
        self.m_v = np.zeros((h + 1, 2 * h))
        self.m_v[:, ::2] = vehicle.dt_s * np.tri(h + 1, h, -1)
        self.s_speed = np.ascontiguousarray(self.m_v[1:])  # (H, 2H) the general constraints
        self.eye, self.tri = np.eye(h), np.tri(h)
        # Hessian of the input and rate terms (halved): w I + w_rate D^T D per input, interleaved
        dtd = 2.0 * np.eye(h) - np.eye(h, k=1) - np.eye(h, k=-1)
        dtd[-1, -1] = 1.0
        self.r = np.zeros((2 * h, 2 * h))
        for c, (w, wr) in enumerate(((config.w_accel, config.w_rate_accel), (config.w_steer, config.w_rate_steer))):
            self.r[c::2, c::2] = w * np.eye(h) + wr * dtd
        # the gradient of the input and rate terms at z = 0 is [u_nom, u_prev] @ r_prev
        self.r_prev = np.vstack((self.r, np.zeros((2, 2 * h))))
        self.r_prev[2 * h, 0], self.r_prev[2 * h + 1, 1] = -config.w_rate_accel, -config.w_rate_steer

    def __reduce__(self) -> tuple:
        # solver workspaces do not pickle; they hold no state between solves, so rebuild them
        return (type(self), (self.config, self.vehicle))

    def solve(self, qp: QPBatch) -> RawBatch:
        hess, grad, bounds, m, offset = self.qp_data(qp)
        k, h = qp.n, self.h
        z = np.zeros((k, 2 * h))
        status, ok = [""] * k, np.zeros(k, dtype=bool)
        lower, upper = bounds[0], bounds[1]
        for r, row in enumerate(qp.rows.tolist()):
            try:
                z[r], status[r], ok[r] = self.solve_row(row, hess[r], grad[r], lower[r], upper[r])
            except Exception as exc:  # noqa: BLE001 - one row's solver problem is that row's failure
                status[r], ok[r] = error_status(exc), False
        controls = qp.u_nom + z.reshape(k, h, 2)
        dx = np.matmul(m.reshape(k, 4 * (h + 1), 2 * h), z[:, :, None]).reshape(k, 4, h + 1)
        if offset is not None:
            dx += offset
        return RawBatch(controls, qp.x_nom + dx.transpose(0, 2, 1), status, ok)

    def qp_data(self, qp: QPBatch) -> tuple:
        """``(hess (k, 2H, 2H), grad (k, 2H), bounds (2, k, 3H), M, m)`` of the condensed QPs:
        bounds lower and upper, 2H simple bounds then H speed rows; ``M`` (k, 4, H+1, 2H) and
        ``m`` (k, 4, H+1) or None the prediction of :func:`condense`."""
        k, h = qp.n, self.h
        m, offset = condense(qp, self.m_v, self.eye, self.tri)
        g = m[:, X : Y + 1, 1:].reshape(k, 2 * h, 2 * h)  # position rows, component-major
        e = qp.x_nom_c[X : Y + 1, :, 1:].transpose(1, 0, 2) - qp.ref.transpose(0, 2, 1)  # (k, 2, H)
        v_free = qp.x_nom_c[V, :, 1:]  # speeds with z = 0
        if offset is not None:
            e += offset[:, X : Y + 1, 1:]
            v_free = v_free + offset[:, V, 1:]
        e = e.reshape(k, 1, 2 * h)
        hess = np.matmul(g.transpose(0, 2, 1), g)
        hess += self.r
        u_flat = qp.u_nom.reshape(k, 2 * h)
        grad = np.matmul(e, g).reshape(k, 2 * h)
        grad += np.matmul(np.concatenate((u_flat, qp.u_prev), axis=1)[:, None], self.r_prev)[
            :, 0
        ]  # per row: the same for any k
        bounds = np.empty((2, k, 3 * h))
        np.subtract(self.u_box, u_flat, out=bounds[:, :, : 2 * h])
        np.subtract(qp.v_bounds, v_free, out=bounds[:, :, 2 * h :])
        return hess, grad, bounds, m, offset

    def solve_row(
        self, row: int, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, str, bool]:  # pragma: no cover - interface
        """Solve one QP: ``row`` is its row of the MPCBatch (for a per-row warm start)."""
        raise NotImplementedError


def condense(qp: QPBatch, m_v: np.ndarray, eye: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Prediction matrices of all rows: ``dx_k = M_k z + m_k`` (see the module docstring).

    :param qp: the linearised QPs (k rows)
    :param m_v: the constant speed rows (H+1, 2H)
    :param eye: identity (H, H)
    :param tri: lower-triangular ones (H, H): the cumulative sum over stages as a product
        (a third of the time of ``np.cumsum`` on these small arrays)
    :return: ``M`` (k, 4, H+1, 2H) and ``m`` (k, 4, H+1), None when no rollout clipped the
        speed (then ``m = 0``)
    """
    k, h = qp.n, eye.shape[0]
    m = np.zeros((k, 4, h + 1, 2 * h))  # row 0 (dx_0 = 0) stays zero
    m[:, V] = m_v
    mv = m[:, V, :h]  # (k, H, 2H): dv_i of stages 0..H-1
    t = qp.apv[:, :, None] * mv  # zero on the steering columns, where B[PSI, delta] goes
    np.multiply(qp.bpd[:, :, None], eye, out=t[:, :, 1::2])
    np.matmul(tri, t, out=m[:, PSI, 1:])  # sums over the stages before: a cumulative sum
    t = qp.j_v.transpose(1, 0, 2)[..., None] * mv[:, None]  # (k, 2, H, 2H)
    t += qp.j_psi.transpose(1, 0, 2)[..., None] * m[:, None, PSI, :h]
    np.matmul(tri, t, out=m[:, X : Y + 1, 1:])
    return m, None if qp.resid_v is None else _offsets(qp, qp.resid_v)


def _offsets(qp: QPBatch, resid_v: np.ndarray) -> np.ndarray:
    """``m`` of :func:`condense`: the deviations that the speed residuals ``resid_v`` (those of
    ``qp``) cause at ``z = 0``."""
    k, h = resid_v.shape
    off = np.zeros((k, 4, h + 1))
    np.add.accumulate(resid_v, axis=1, out=off[:, V, 1:])
    np.add.accumulate(qp.apv * off[:, V, :h], axis=1, out=off[:, PSI, 1:])
    t = qp.j_v.transpose(1, 0, 2) * off[:, None, V, :h]
    t += qp.j_psi.transpose(1, 0, 2) * off[:, None, PSI, :h]
    np.add.accumulate(t, axis=2, out=off[:, X : Y + 1, 1:])
    return off


class DaqpQP(DenseQP):
    """The condensed QP solved by DAQP (dual active set).

    One ``daqp.Model`` per row of the MPCBatch: DAQP starts each solve from the working set of
    its previous one, so every row warm-starts from its own previous active set (and a row
    solves exactly as an ``MPC`` of its own would). DAQP keeps pointers to the arrays it is
    given (it reads them again at a later ``update`` of another argument), so every ``update``
    passes all four, and each row's arrays stay referenced until its next solve.
    """

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        super().__init__(config, vehicle)
        import daqp

        self.daqp = daqp
        self.models: dict[int, tuple] = {}  # row -> (model, the arrays it points into)

    def _model(self, row: int):  # noqa: ANN202 - daqp.Model
        h = self.h
        ones = np.ones(3 * h)
        data = (np.eye(2 * h), np.zeros(2 * h), -ones, ones, np.zeros(3 * h, dtype=np.int32))
        model = self.daqp.Model()
        model.setup(data[0], data[1], self.s_speed, data[3], data[2], data[4])
        model.settings = {"eps_prox": 0.0}  # the Hessian is positive definite (MPCConfig checks it)
        self.models[row] = (model, data)
        return model

    def solve_row(
        self, row: int, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, str, bool]:
        entry = self.models.get(row)
        model = self._model(row) if entry is None else entry[0]
        model.update(H=hess, f=grad, bupper=upper, blower=lower)
        self.models[row] = (model, (hess, grad, lower, upper))
        x, _, flag, _ = model.solve()
        return x, f"daqp exitflag {flag}", flag in DAQP_OK


class ProxQP(DenseQP):
    """The condensed QP solved by ProxQP (``proxsuite``, dense, box constraints)."""

    #: ProxQP's absolute tolerance: at its default 1e-5 the first control disagrees with cvxpy
    #: by more than 1e-4 on some states
    EPS_ABS = 1e-9

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        super().__init__(config, vehicle)
        try:
            from proxsuite import proxqp
        except ImportError as exc:
            raise ImportError("MPC backend 'proxqp' needs proxsuite: pip install proxsuite") from exc
        h = self.h
        self.qp = proxqp.dense.QP(2 * h, 0, h, True)
        self.qp.settings.eps_abs = self.EPS_ABS
        self.qp.settings.eps_rel = 0.0
        self.qp.settings.verbose = False
        # its default warm start from the previous result (another QP here) reported feasible
        # QPs infeasible and returned first controls 0.1 off cvxpy's; a cold start agrees
        self.qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
        self.solved = proxqp.QPSolverOutput.PROXQP_SOLVED
        ones = np.ones(3 * h)
        self.qp.init(np.eye(2 * h), np.zeros(2 * h), None, None, self.s_speed, -ones[:h], ones[:h], -ones[h:], ones[h:])

    def solve_row(
        self, row: int, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, str, bool]:
        nb = 2 * self.h
        self.qp.update(hess, grad, None, None, self.s_speed, lower[nb:], upper[nb:], lower[:nb], upper[:nb])
        self.qp.solve()
        status = self.qp.results.info.status
        return self.qp.results.x.copy(), str(status), status == self.solved


class PiqpQP(DenseQP):
    """The condensed QP solved by PIQP (dense proximal interior point)."""

    EPS = 1e-9

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        super().__init__(config, vehicle)
        try:
            import piqp
        except ImportError as exc:
            raise ImportError("MPC backend 'piqp' needs piqp: pip install piqp") from exc
        h = self.h
        self.solver = piqp.DenseSolver()
        self.solver.settings.verbose = False
        self.solver.settings.eps_abs = self.EPS
        self.solver.settings.eps_rel = 0.0
        self.solved = piqp.PIQP_SOLVED
        ones = np.ones(3 * h)
        self.solver.setup(
            np.eye(2 * h), np.zeros(2 * h), None, None, self.s_speed, -ones[:h], ones[:h], -ones[h:], ones[h:]
        )

    def solve_row(
        self, row: int, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, str, bool]:
        nb = 2 * self.h
        self.solver.update(P=hess, c=grad, h_l=lower[nb:], h_u=upper[nb:], x_l=lower[:nb], x_u=upper[:nb])
        status = self.solver.solve()
        return np.array(self.solver.result.x), str(status), status == self.solved
