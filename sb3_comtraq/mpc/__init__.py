"""Tracking MPC, the low-level policy of ComTraQ-MPC (see :mod:`sb3_comtraq.mpc.core`).

``MPC`` plans one vehicle; ``MPCBatch`` plans ``n`` independent ones together (the batched
simulator's sub-episodes); the backends live in :mod:`sb3_comtraq.mpc.dense` (condensed QP,
DAQP by default) and :mod:`sb3_comtraq.mpc.sparse` (Clarabel, cvxpy, SLSQP).
"""

from sb3_comtraq.mpc.config import BACKEND_ALIASES, BACKENDS, DEFAULT_BACKEND, OPTIONAL_BACKENDS, MPCConfig
from sb3_comtraq.mpc.core import MPC, MPCBatch, MPCBatchResult, MPCResult, plan_cost, rollout, rollout_batch

__all__ = [
    "BACKENDS",
    "BACKEND_ALIASES",
    "DEFAULT_BACKEND",
    "MPC",
    "OPTIONAL_BACKENDS",
    "MPCBatch",
    "MPCBatchResult",
    "MPCConfig",
    "MPCResult",
    "plan_cost",
    "rollout",
    "rollout_batch",
]
