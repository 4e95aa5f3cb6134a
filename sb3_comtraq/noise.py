"""Slip (heading disturbance) models, by preset name.

The plant adds ``w_k = sigma(u_k) * eps_k`` to the heading each step. ``eps_k ~ N(0, 1)`` is drawn
for the whole episode at ``reset(seed)``, independent of the actions (common random numbers), so
two policies run with the same seed meet the same disturbances. The particle filter knows
``sigma(u)`` (the noise statistics) but never the realisation ``eps``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_comtraq.dynamics import VehicleParams


@dataclass(frozen=True)
class SlipModel:
    """Heading slip whose standard deviation grows with steering and acceleration.

    ``sigma(a, delta) = base + per_steer * |delta| / steer_max + per_accel * |a| / accel_max`` [rad]

    :param name: preset name, for logs and tables
    :param base_rad: slip std with the wheels straight and no acceleration [rad/step]
    :param per_steer_rad: extra std at full steering lock [rad/step]
    :param per_accel_rad: extra std at full acceleration or braking [rad/step]
    """

    name: str
    base_rad: float
    per_steer_rad: float = 0.0
    per_accel_rad: float = 0.0

    def __post_init__(self) -> None:
        for field in ("base_rad", "per_steer_rad", "per_accel_rad"):
            value = getattr(self, field)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"SlipModel.{field} must be a finite number >= 0, got {value!r}")

    def sigma(self, u: np.ndarray, vehicle: VehicleParams) -> float:
        """Slip standard deviation [rad] for control ``u = (a, delta)``."""
        a = min(abs(float(u[0])) / vehicle.accel_max, 1.0)
        delta = min(abs(float(u[1])) / vehicle.steer_max_rad, 1.0)
        return self.base_rad + self.per_steer_rad * delta + self.per_accel_rad * a

    @property
    def coefficients(self) -> tuple[float, float, float]:
        """``(base_rad, per_steer_rad, per_accel_rad)``, one row of :func:`slip_std_batch`."""
        return (self.base_rad, self.per_steer_rad, self.per_accel_rad)


def slip_std_batch(coefficients: np.ndarray, u: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """:meth:`SlipModel.sigma` of ``N`` episodes at once [rad], shape (N,).

    :param coefficients: (N, 3), each episode's :attr:`SlipModel.coefficients`
    :param u: controls (N, 2)
    """
    a = np.minimum(np.abs(u[:, 0]) / vehicle.accel_max, 1.0)
    delta = np.minimum(np.abs(u[:, 1]) / vehicle.steer_max_rad, 1.0)
    return coefficients[:, 0] + coefficients[:, 1] * delta + coefficients[:, 2] * a


#: ``paper``: constant 15 deg per step, the paper's setting. ``turning``: 3 deg on a straight
#: cruise, up to 3 + 12 + 4 = 19 deg at full lock under full acceleration: wheel slip grows with
#: lateral and longitudinal load, so *when* to localize matters. (A harsher 2 + 20 + 6 deg made
#: the MPC's full-lock correction after each update cause more belief error than the update
#: removed: passive localization then earned a higher paper reward than periodic.)
#: ``none``: noise-free (debugging).
NOISE_PRESETS: dict[str, SlipModel] = {
    "paper": SlipModel("paper", base_rad=float(np.deg2rad(15.0))),
    "turning": SlipModel(
        "turning",
        base_rad=float(np.deg2rad(3.0)),
        per_steer_rad=float(np.deg2rad(12.0)),
        per_accel_rad=float(np.deg2rad(4.0)),
    ),
    "none": SlipModel("none", base_rad=0.0),
}


def get_noise(noise: str | SlipModel) -> SlipModel:
    """Resolve a preset name (or pass a :class:`SlipModel` through)."""
    if isinstance(noise, SlipModel):
        return noise
    try:
        return NOISE_PRESETS[noise]
    except (KeyError, TypeError):
        raise ValueError(f"unknown noise preset {noise!r}; choose one of {sorted(NOISE_PRESETS)} or pass a SlipModel") from None
