"""What the MPC core hands its backends, and what they hand back (internal to ``sb3_comtraq.mpc``).

One :class:`QPBatch` holds the linearised QPs of ``k`` sub-problems, stacked on the first axis;
a backend returns one :class:`RawBatch` for them. A backend never raises for one row: a solver
error in a row is that row's failure (``ok`` False, status ``"error: ..."``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The iterated first solve stops when no planned control moved more than this [m/s^2 or rad].
SQP_TOL = 1e-3

#: Below this reference speed [m/s] a standing plan is not a stall (the reference stops too).
STALL_MIN_REF_SPEED = 0.02


@dataclass
class QPBatch:
    """``k`` linearised QPs in deviations from their nominal trajectories (arrays read-only).

    The Jacobian entries are those of :func:`sb3_comtraq.dynamics.linearize` that are neither 0
    nor 1 (the test of the linearisation's sparsity guards this): ``A[X, V] = axv``,
    ``A[X, PSI] = axp``, ``A[Y, V] = ayv``, ``A[Y, PSI] = ayp``, ``A[PSI, V] = apv``,
    ``B[PSI, delta] = bpd`` and ``B[V, a] = dt``. ``resid_v`` is ``f(x_i, u_i) - x_{i+1}`` of the
    speed (nonzero only where the rollout clipped the speed; the other components are zero).
    """

    x_nom: np.ndarray  # (k, H+1, 4) nominal states (a transposed view of x_nom_c)
    x_nom_c: np.ndarray  # (4, k, H+1) the same, component-major
    u_nom: np.ndarray  # (k, H, 2) nominal controls
    jac: dict[str, np.ndarray]  # name -> (k, H), names as above
    resid_v: np.ndarray  # (k, H)
    ref: np.ndarray  # (k, H, 2)
    u_prev: np.ndarray  # (k, 2)
    v_lo: np.ndarray  # (k, H) speed bounds of v_1..v_H [m/s]
    v_hi: np.ndarray  # (k, H)

    @property
    def n(self) -> int:
        """Number of sub-problems."""
        return self.u_nom.shape[0]


@dataclass
class RawBatch:
    """What a backend returns for a :class:`QPBatch`: plans and the solver's verdict per row."""

    controls: np.ndarray  # (k, H, 2)
    states: np.ndarray  # (k, H+1, 4)
    status: list[str]
    ok: np.ndarray  # (k,) bool


class Backend:
    """Interface of a backend: ``solve(qp) -> RawBatch``."""

    #: whether the first solve after a reset iterates the linearisation
    iterate_first = True

    def solve(self, qp: QPBatch) -> RawBatch:  # pragma: no cover - interface
        raise NotImplementedError


def input_gradient(u_nom: np.ndarray, u_prev: np.ndarray, w_input: np.ndarray, w_rate: np.ndarray) -> np.ndarray:
    """Gradient at ``du = 0`` of the input and rate terms, shape (k, H, 2).

    With the difference operator ``D`` (``(D u)_0 = u_0``, ``(D u)_i = u_i - u_{i-1}``) the rate
    term is ``w_rate ||D u - e_0 u_prev||^2``, of gradient ``2 w_rate D^T (D u - e_0 u_prev)``.

    :param u_nom: nominal controls, shape (k, H, 2)
    :param u_prev: previous controls, shape (k, 2)
    """
    rate = np.empty_like(u_nom)
    np.subtract(u_nom[:, 0], u_prev, out=rate[:, 0])
    np.subtract(u_nom[:, 1:], u_nom[:, :-1], out=rate[:, 1:])
    rate[:, :-1] -= rate[:, 1:]  # D^T y: y_i - y_{i+1}
    return 2.0 * (w_rate * rate + w_input * u_nom)


def error_status(exc: BaseException) -> str:
    """Status string of a row whose solver raised."""
    return f"error: {type(exc).__name__}: {exc}"
