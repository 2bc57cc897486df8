"""The platoon plant: true vehicle states and noisy own-position measurements.

The plant starts in the planned formation (spacing ``d = h v + D`` behind each
predecessor, all at the same speed) perturbed by the configured spread, then
evolves every vehicle by ``x_{k+1} = A x_k + B u_k`` with the configured inputs
and measures ``y^i_k = p^i_k + r^i_k``, ``r ~ N(0, noise_variance)``.

All randomness comes from one seeded generator, drawn in a fixed order (initial
state, then per step the inputs then the noise), so the in-process simulation
and the plant process produce the same trajectory from the same seed.
"""

from __future__ import annotations

import numpy as np

from platoon.config import Config

__all__ = ["Plant", "planned_formation"]


def planned_formation(config: Config) -> np.ndarray:
    """(3n,) formation every estimate starts from: leader ahead, followers at ``h v + D``."""
    n, speed = config.platoon.vehicles, config.initial.speed
    gap = config.platoon.h * speed + config.platoon.D
    x0 = np.zeros((n, 3))
    x0[:, 0] = config.initial.leader_position - gap * np.arange(n)
    x0[:, 1] = speed
    return x0.ravel()


class Plant:
    """The true platoon, advanced one sample at a time.

    Parameters
    ----------
    config : Config
        Model, inputs, noise and initial spread.
    seed : int
        Seed of the plant's random generator.

    Attributes
    ----------
    k : int
        Index of the current sample (0 before the first :meth:`step`).
    x : (3n,) array
        True state of the platoon at sample ``k``.
    """

    def __init__(self, config: Config, seed: int) -> None:
        n = config.platoon.vehicles
        self._rng = np.random.default_rng(seed)
        self._A_g = config.model.A_g(n)
        self._B_g = config.model.B_g(n)
        self._C_g = config.model.C_g(n)
        self._input_std = np.sqrt(config.inputs.variance)
        self._noise_std = np.sqrt(config.noise_variance)
        spread = np.tile(config.initial.std, n)
        self.k = 0
        self.x = planned_formation(config) + spread * self._rng.standard_normal(3 * n)

    def step(self) -> np.ndarray:
        """Advance to sample ``k + 1`` and return the (n,) measurements ``y_k``."""
        n = self._B_g.shape[1]
        u = self._input_std * self._rng.standard_normal(n)  # nearly-constant-acceleration input
        r = self._noise_std * self._rng.standard_normal(n)
        self.x = self._A_g @ self.x + self._B_g @ u  # x_k = A_g x_{k-1} + B_g u_{k-1}
        self.k += 1
        return self._C_g @ self.x + r  # y_k = C_g x_k + r_k
