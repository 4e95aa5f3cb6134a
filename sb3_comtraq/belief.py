"""Particle-filter belief over the physical state ``(x, y, v, psi)``.

Passive localization only propagates the particles through the motion model with slip drawn
from the known noise statistics (there is no observation between active updates). An active
localization update collapses the particles onto the observed true state, plus optional SLAM
noise. Vectorised numpy, one generator passed in by the environment.
"""

from __future__ import annotations

import math

import numpy as np

from sb3_comtraq.dynamics import PSI, STATE_DIM, VehicleParams, step


class ParticleBelief:
    """A cloud of particles propagated through :func:`sb3_comtraq.dynamics.step`.

    :param n_particles: number of particles
    :param vehicle: vehicle parameters shared with the plant
    :param slam_noise_std: std of the active-update measurement noise per state dimension
        ``(x [m], y [m], v [m/s], psi [rad])``; zeros give an exact fix
    """

    def __init__(self, n_particles: int = 1000, vehicle: VehicleParams = VehicleParams(), slam_noise_std: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> None:
        if int(n_particles) < 1:
            raise ValueError(f"n_particles must be >= 1, got {n_particles!r}")
        self.n_particles = int(n_particles)
        self.vehicle = vehicle
        self.slam_noise_std = np.asarray(slam_noise_std, dtype=float)
        if self.slam_noise_std.shape != (STATE_DIM,) or np.any(self.slam_noise_std < 0):
            raise ValueError(f"slam_noise_std must be 4 values >= 0 (x, y, v, psi), got {slam_noise_std!r}")
        # stored as (4, N) so that each state dimension is contiguous; ``particles`` is its (N, 4) view
        self._p = np.zeros((STATE_DIM, self.n_particles))
        self.steps_since_update = 0
        self._rng = np.random.default_rng()
        self._eps = np.empty(self.n_particles)

    @property
    def particles(self) -> np.ndarray:
        """The particles, shape (N, 4): ``(x, y, v, psi)`` per row."""
        return self._p.T

    def reset(self, state: np.ndarray, rng: np.random.Generator) -> None:
        """Start an episode with every particle at the known initial ``state``."""
        self._rng = rng
        self._p[:] = np.asarray(state, dtype=float)[:, None]
        self.steps_since_update = 0

    def predict(self, u: np.ndarray, slip_std_rad: float) -> None:
        """Passive step: propagate every particle with its own slip draw."""
        self._rng.standard_normal(out=self._eps)
        self._eps *= slip_std_rad
        step(self.particles, u, self._eps, self.vehicle, out=self.particles)
        self.steps_since_update += 1

    def localize(self, true_state: np.ndarray) -> None:
        """Active update: collapse onto the observed true state (plus SLAM noise)."""
        self._p[:] = np.asarray(true_state, dtype=float)[:, None]
        if np.any(self.slam_noise_std > 0):
            self._p += self._rng.standard_normal(self._p.shape) * self.slam_noise_std[:, None]
        self.steps_since_update = 0

    def mean_and_std(self) -> tuple[np.ndarray, np.ndarray]:
        """Belief mean and per-dimension standard deviation, in one pass over the particles.

        The heading is averaged on the circle and its spread is the circular standard deviation
        ``sqrt(-2 ln R)`` [rad], ``R`` the mean resultant length.
        """
        p = self._p
        n = p.shape[1]
        mean = p.sum(axis=1) / n
        var = np.einsum("ij,ij->i", p, p) / n - mean * mean  # one pass; spreads >> 1e-8 m here
        std = np.sqrt(np.maximum(var, 0.0))
        psi = p[PSI]
        sin_m, cos_m = float(np.sin(psi).sum()) / n, float(np.cos(psi).sum()) / n
        mean[PSI] = math.atan2(sin_m, cos_m)
        r = min(math.hypot(sin_m, cos_m), 1.0)
        std[PSI] = math.sqrt(-2.0 * math.log(max(r, 1e-12)))
        return mean, std
