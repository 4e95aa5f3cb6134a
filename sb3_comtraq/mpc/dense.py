"""Dense backends: the QP condensed onto the controls, solved by a dense QP solver.

The deviation dynamics (``dx_0 = 0``; only these Jacobian entries are neither 0 nor 1)::

    dv_{i+1}   = dv_i + dt da_i + r_i                  (r_i: speed residual of a clipped rollout)
    dpsi_{i+1} = dpsi_i + apv_i dv_i + bpd_i ddelta_i
    dx_{i+1}   = dx_i + axv_i dv_i + axp_i dpsi_i
    dy_{i+1}   = dy_i + ayv_i dv_i + ayp_i dpsi_i

are linear in ``z = [da_0, ddelta_0, da_1, ...]`` (2H numbers, stage-interleaved), so every
predicted state is ``M_k z + m_k``. :func:`condense` builds ``M`` and ``m`` of all ``k`` rows at
once, with one cumulative sum per state component (the sums over ``i < k`` above), into one
array of shape (4, k, H+1, 2H+1) whose last column is ``m``. The QP in ``z``::

    min  ||G z + e||^2 + (input and rate terms)     G, e: the position rows of M, m minus ref
    s.t. -u_max - u_nom <= z <= u_max - u_nom       (simple bounds)
         v_lo - v_nom - m_v <= S z <= v_hi - v_nom - m_v   (S = dt * lower-triangular: constant)

has 2H variables, 2H simple bounds and H general constraints. Its Hessian ``2 (G^T G + R)`` is
positive definite when each input has a positive weight (``MPCConfig`` checks it): ``R`` is
``w I + w_rate D^T D`` per input, ``D`` the (invertible) difference operator.

Solvers: DAQP (dual active set, ``daqp.Model`` reused across solves: the default), ProxQP
(``proxsuite``, dense) and PIQP (dense), the last two when installed. The rows are solved one
after the other; the plan states are ``x_nom + M z + m`` (the linear prediction, as the sparse
backends return).
"""

from __future__ import annotations

import numpy as np

from sb3_comtraq.dynamics import PSI, V, X, Y, VehicleParams
from sb3_comtraq.mpc._qp import Backend, QPBatch, RawBatch, error_status, input_gradient
from sb3_comtraq.mpc.config import MPCConfig

__all__ = ["DaqpQP", "DenseQP", "PiqpQP", "ProxQP", "condense"]

#: DAQP exit flags of a usable optimum (1: optimal; 2: optimal with soft constraints violated,
#: which cannot happen here: no constraint is soft).
DAQP_OK = (1, 2)


class DenseQP(Backend):
    """Condensing shared by the dense solvers; subclasses solve one row (``solve_row``).

    :param config: horizon and weights
    :param vehicle: bounds and time step
    """

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        self.config, self.vehicle = config, vehicle
        h = config.horizon
        self.h = h
        dt = vehicle.dt_s
        self.u_max = np.array([vehicle.accel_max, vehicle.steer_max_rad])
        self.w_input = np.array([config.w_accel, config.w_steer])
        self.w_rate = np.array([config.w_rate_accel, config.w_rate_steer])
        # speed rows of M: dv_k = dt * sum_{j<k} da_j (+ m_v, the last column, written per solve)
        self.m_v = np.zeros((h + 1, 2 * h + 1))
        self.m_v[:, : 2 * h : 2] = dt * np.tri(h + 1, h, -1)
        self.s_speed = np.ascontiguousarray(self.m_v[1:, : 2 * h])  # (H, 2H) general constraints
        # flat positions of B[PSI, delta] of stage i in a (H, 2H+1) block: column 2i+1 of row i
        self.bpd_pos = np.arange(h) * (2 * h + 1) + 2 * np.arange(h) + 1
        # constant Hessian of the input and rate terms (times 2), stage-interleaved
        dtd = 2.0 * np.eye(h) - np.eye(h, k=1) - np.eye(h, k=-1)
        dtd[-1, -1] = 1.0
        self.r2 = np.zeros((2 * h, 2 * h))
        for c in range(2):
            self.r2[c::2, c::2] = 2.0 * (self.w_input[c] * np.eye(h) + self.w_rate[c] * dtd)

    def __reduce__(self) -> tuple:
        # solver workspaces do not pickle; they hold no state between solves, so rebuild them
        return (type(self), (self.config, self.vehicle))

    def solve(self, qp: QPBatch) -> RawBatch:
        hess, grad, lower, upper, m = self.qp_data(qp)
        k, h = qp.n, self.h
        z = np.zeros((k, 2 * h))
        status, ok = [""] * k, np.zeros(k, dtype=bool)
        for r in range(k):
            try:
                z[r], status[r], ok[r] = self.solve_row(hess[r], grad[r], lower[r], upper[r])
            except Exception as exc:  # noqa: BLE001 - one row's solver problem is that row's failure
                status[r], ok[r] = error_status(exc), False
        controls = qp.u_nom + z.reshape(k, h, 2)
        states_c = qp.x_nom_c + m[..., 2 * h]
        states_c += np.matmul(m[..., : 2 * h], z[None, :, :, None])[..., 0]
        return RawBatch(controls, states_c.transpose(1, 2, 0), status, ok)

    def qp_data(self, qp: QPBatch) -> tuple[np.ndarray, ...]:
        """Hessian (k, 2H, 2H), gradient (k, 2H), bounds (k, 3H) (2H simple, then H speed rows)
        of the condensed QPs, and the prediction ``M | m`` (4, k, H+1, 2H+1)."""
        k, h = qp.n, self.h
        m = condense(qp, self.m_v, self.bpd_pos)
        g = m[X : Y + 1, :, 1:, : 2 * h].transpose(1, 0, 2, 3).reshape(k, 2 * h, 2 * h)  # (k, 2H, 2H)
        e = qp.x_nom_c[X : Y + 1, :, 1:] + m[X : Y + 1, :, 1:, 2 * h]
        e -= qp.ref.transpose(2, 0, 1)
        e = e.transpose(1, 0, 2).reshape(k, 1, 2 * h)
        gt = g.transpose(0, 2, 1)
        hess = np.matmul(gt, g)
        hess *= 2.0
        hess += self.r2
        grad = np.matmul(e, g)[:, 0]
        grad *= 2.0
        grad += input_gradient(qp.u_nom, qp.u_prev, self.w_input, self.w_rate).reshape(k, 2 * h)
        lower, upper = np.empty((k, 3 * h)), np.empty((k, 3 * h))
        np.subtract(-self.u_max, qp.u_nom, out=lower[:, : 2 * h].reshape(k, h, 2))
        np.subtract(self.u_max, qp.u_nom, out=upper[:, : 2 * h].reshape(k, h, 2))
        v_free = qp.x_nom_c[V, :, 1:] + m[V, :, 1:, 2 * h]  # speed with z = 0
        np.subtract(qp.v_lo, v_free, out=lower[:, 2 * h :])
        np.subtract(qp.v_hi, v_free, out=upper[:, 2 * h :])
        return hess, grad, lower, upper, m

    def solve_row(
        self, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, str, bool]:  # pragma: no cover - interface
        raise NotImplementedError


def condense(qp: QPBatch, m_v: np.ndarray, bpd_pos: np.ndarray) -> np.ndarray:
    """Prediction matrices of all rows: ``dx_k = M_k z + m_k`` (see the module docstring).

    :param qp: the linearised QPs (k rows)
    :param m_v: the constant speed rows (H+1, 2H+1)
    :param bpd_pos: flat positions of ``bpd_i`` in a (H, 2H+1) block
    :return: shape (4, k, H+1, 2H+1), component-major; the last column is ``m``
    """
    k, h = qp.n, m_v.shape[1] // 2
    jac = qp.jac
    m = np.empty((4, k, h + 1, 2 * h + 1))
    m[:, :, 0] = 0.0
    m[V] = m_v
    if qp.resid_v.any():  # a clipped rollout: the speed residuals add up
        np.cumsum(qp.resid_v, axis=1, out=m[V, :, 1:, 2 * h])
    mv = m[V, :, :h]  # (k, H, 2H+1): dv_i of stages 0..H-1
    t = jac["apv"][:, :, None] * mv
    t.reshape(k, -1)[:, bpd_pos] += jac["bpd"]
    np.cumsum(t, axis=1, out=m[PSI, :, 1:])
    mpsi = m[PSI, :, :h]
    for comp, a_v, a_psi in ((X, "axv", "axp"), (Y, "ayv", "ayp")):
        t = jac[a_v][:, :, None] * mv
        t += jac[a_psi][:, :, None] * mpsi
        np.cumsum(t, axis=1, out=m[comp, :, 1:])
    return m


class DaqpQP(DenseQP):
    """The condensed QP solved by DAQP (dual active set), one ``daqp.Model`` reused.

    DAQP keeps pointers to the arrays it is given, so each row's data is copied into buffers
    that this object owns and hands over unchanged.
    """

    def __init__(self, config: MPCConfig, vehicle: VehicleParams) -> None:
        super().__init__(config, vehicle)
        import daqp

        h = self.h
        self.hess, self.grad = np.eye(2 * h), np.zeros(2 * h)
        self.lower, self.upper = np.full(3 * h, -1.0), np.ones(3 * h)
        self.model = daqp.Model()
        self.sense = np.zeros(3 * h, dtype=np.int32)
        self.model.setup(self.hess, self.grad, self.s_speed, self.upper, self.lower, self.sense)

    def solve_row(self, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, str, bool]:
        self.hess[:] = hess
        self.grad[:] = grad
        self.lower[:] = lower
        self.upper[:] = upper
        # a cold start (sense given) each row: with the model's warm start a row's result would
        # depend, at 1e-15, on the row solved before it, and the closed loop amplifies that
        self.sense[:] = 0
        self.model.update(H=self.hess, f=self.grad, bupper=self.upper, blower=self.lower, sense=self.sense)
        x, _, flag, _ = self.model.solve()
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
        self.solved = proxqp.QPSolverOutput.PROXQP_SOLVED
        ones = np.ones(3 * h)
        self.qp.init(np.eye(2 * h), np.zeros(2 * h), None, None, self.s_speed, -ones[:h], ones[:h], -ones[h:], ones[h:])

    def solve_row(self, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, str, bool]:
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
        self.solver.setup(np.eye(2 * h), np.zeros(2 * h), None, None, self.s_speed, -ones[:h], ones[:h], -ones[h:], ones[h:])

    def solve_row(self, hess: np.ndarray, grad: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, str, bool]:
        nb = 2 * self.h
        self.solver.update(P=hess, c=grad, h_l=lower[nb:], h_u=upper[nb:], x_l=lower[:nb], x_u=upper[:nb])
        status = self.solver.solve()
        return np.array(self.solver.result.x), str(status), status == self.solved
