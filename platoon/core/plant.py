"""The platoon plant: true vehicle states and noisy own-position measurements.

The plant starts in the planned formation (spacing ``d = h v + D`` behind each
predecessor, all at the same speed) perturbed by the configured spread, then
evolves every vehicle by ``x_{k+1} = A x_k + B u_k`` with the configured inputs
and measures ``y^i_k = p^i_k + r^i_k``, ``r ~ N(0, noise_variance)``, as the sensors report it
(``[faults] sensor``: a failing sensor, :class:`platoon.core.misbehaviour.SensorFaults`).

Inputs (``[inputs] model``): ``nca`` is the paper's white random input;
``cacc`` is a leader tracking a speed profile and followers holding the spacing
with a constant-time-headway controller (see :func:`cacc_inputs`), plus a white
disturbance.

All randomness comes from one seeded generator, drawn in a fixed order (initial
state, then per step the inputs then the noise), so the in-process simulation
and the plant process produce the same trajectory from the same seed.
"""

from __future__ import annotations

import math

import numpy as np

from platoon.core.config import Config, InputSettings
from platoon.core.misbehaviour import SensorFault, SensorFaults

__all__ = ["Plant", "cacc_inputs", "leader_speed", "make_plant", "planned_formation"]


def planned_formation(config: Config) -> np.ndarray:
    """(3n,) formation every estimate starts from: leader ahead, followers at ``h v + D``."""
    n, speed = config.platoon.vehicles, config.initial.speed
    gap = config.platoon.h * speed + config.platoon.D
    x0 = np.zeros((n, 3))
    x0[:, 0] = config.initial.leader_position - gap * np.arange(n)
    x0[:, 1] = speed
    return x0.ravel()


def leader_speed(settings: InputSettings, speed: float, t: float) -> float:
    """Speed the leader tracks at time ``t`` (``speed`` is the initial one)."""
    match settings.profile:
        case "sinusoid":
            return speed + settings.amplitude * math.sin(2 * math.pi * t / settings.period)
        case "braking":
            return speed if t < settings.brake_at else settings.brake_to
    return speed


def cacc_inputs(config: Config, x: np.ndarray, t: float) -> np.ndarray:
    """(n,) inputs of a leader tracking its speed profile and followers keeping ``d = h v + D``.

    Follower i commands ``a_i* = kp e_i + kd (v_{i-1} - v_i - h a_i)`` with the
    spacing error ``e_i = p_{i-1} - p_i - (h v_i + D)`` (constant time headway);
    the leader commands ``a_0* = kd (v_ref(t) - v_0)``. The paper's ``B = [0, 0, 1/tau]``
    has no factor ``T``, so the acceleration settles at ``u / T``: the input is
    ``u = T a*``.
    """
    s, platoon = config.inputs, config.platoon
    p, v, a = x.reshape(-1, 3).T
    commanded = np.empty(p.size)
    commanded[0] = s.kd * (leader_speed(s, config.initial.speed, t) - v[0])
    e = p[:-1] - p[1:] - (platoon.h * v[1:] + platoon.D)
    commanded[1:] = s.kp * e + s.kd * (v[:-1] - v[1:] - platoon.h * a[1:])
    return platoon.T * commanded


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
        self._config = config
        self._input_std = np.sqrt(config.inputs.variance)
        self._noise_std = np.sqrt(config.noise_variance)
        spread = np.tile(config.initial.std, n)
        self.k = 0
        self.x = planned_formation(config) + spread * self._rng.standard_normal(3 * n)
        vehicles = tuple(range(1, n + 1))
        self._sensors = SensorFaults(
            config.faults.sensor, vehicles, config.platoon.T, config.noise_variance, seed
        )

    #: The vehicles off the road: none of the model's ever leaves (a SUMO plant's may).
    gone: frozenset[int] = frozenset()

    def fail_sensor(self, fault: SensorFault) -> None:
        """Vehicle ``fault.vehicle``'s sensor fails from ``fault.start`` on (a fault played live)."""
        self._sensors.add(fault)

    def step(self) -> np.ndarray:
        """Advance to sample ``k + 1`` and return the (n,) measurements ``y_k``."""
        n = self._B_g.shape[1]
        u = self._input_std * self._rng.standard_normal(n)  # nearly-constant-acceleration input
        if self._config.inputs.model == "cacc":
            u += cacc_inputs(self._config, self.x, self.k * self._config.platoon.T)
        r = self._noise_std * self._rng.standard_normal(n)
        self.x = self._A_g @ self.x + self._B_g @ u  # x_k = A_g x_{k-1} + B_g u_{k-1}
        self.k += 1
        return self._sensors.apply(self.k, self._C_g @ self.x + r)  # y_k = C_g x_k + r_k, as the sensors say


def make_plant(config: Config, seed: int):
    """The plant ``[plant] source`` says: this model's :class:`Plant`, or SUMO's
    (:class:`platoon.core.sumo_plant.SumoPlant`, which imports libsumo)."""
    if config.plant.source == "sumo":
        from platoon.core.sumo_plant import SumoPlant  # the optional extra

        return SumoPlant(config, seed)
    return Plant(config, seed)
