r"""A plant driven by SUMO: real car-following traffic instead of the observer's own model.

With ``[plant] source = "sumo"`` (``platoon.core.plant.make_plant``) the truth is SUMO's, run in
process through libsumo (the ``sumo`` extra: ``pip install 'platoon-observer[sumo]'``), stepping
with the platoon's ``T``, along ``route`` (edges of ``net``, or of a straight road it writes):
vehicle 1 leads, on ``leader_cycle`` (its target speed over time, set each step; SUMO keeps it
within its accelerations) or, without one, as SUMO drives it (speed limits, junctions), and the
followers drive by SUMO's ``follower_model`` (CACC, ACC, IDM or Krauss, with
``follower_parameters`` on their vType). They start in the planned formation (``d = h v + D``
apart, at the configured speed; SUMO inserts them one by one before the first sample, at which
the leader is at its configured position). A position is how far along the route a vehicle is
(where it started on the first edge, plus its odometer: continuous across edges). Each sample
the plant reports SUMO's ``(p, v, a)`` as the truth and each position plus
``N(0, noise_variance)`` from its own seeded generator (and ``[faults] sensor``) as the
measurements: SUMO is deterministic, so a run is the same to the bit every time. A vehicle
removed from the road (``[plant] leave``) is no longer measured; its truth coasts on (``x = A x``)
until it enters again (``[plant] enter``): SUMO puts it behind the last vehicle, at that one's
speed, once there is room (a car joining at the tail, not cutting in where it was).

libsumo runs one simulation a process: a new plant ends the one before.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from platoon.core.config import Config
from platoon.core.errors import PlatoonError
from platoon.core.misbehaviour import SensorFault, SensorFaults
from platoon.core.plant import planned_formation

__all__ = ["SumoError", "SumoPlant", "leader_target", "require_sumo", "sumo_available"]

#: Where on the road the leader starts [m]: room behind it for the followers.
START_MARGIN = 50.0


class SumoError(PlatoonError, RuntimeError):
    """SUMO is not installed, or refused the road or the platoon."""


def _libsumo():
    """libsumo, imported quietly (it prints a warning about pyarrow's version on import)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo
    except ImportError:
        raise SumoError(
            "[plant] source 'sumo' needs libsumo: pip install 'platoon-observer[sumo]' (libsumo 1.28)"
        ) from None
    return libsumo


def require_sumo() -> None:
    """Raise :class:`SumoError` (which says what to install) unless libsumo imports here."""
    _libsumo()


def sumo_available() -> bool:
    """Whether libsumo imports here."""
    try:
        require_sumo()
    except SumoError:
        return False
    return True


def leader_target(cycle: tuple[tuple[float, float], ...], speed: float, t: float) -> float:
    """The leader's target speed at time ``t``: ``cycle`` interpolated linearly, held at its ends."""
    if not cycle:
        return speed
    times, speeds = zip(*cycle, strict=True)
    return float(np.interp(t, times, speeds))


def _straight_road(length: float, speed: float, directory: Path) -> Path:
    """A one-lane straight road, ``length`` m long at ``speed`` m/s, as netconvert would write it."""
    path = directory / "road.net.xml"
    path.write_text(
        f"""<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50">
    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,{length:.2f},0.00"
              origBoundary="0.00,0.00,{length:.2f},0.00" projParameter="!"/>
    <edge id="road" from="start" to="end" priority="-1">
        <lane id="road_0" index="0" speed="{speed:.2f}" length="{length:.2f}"
              shape="0.00,-1.60 {length:.2f},-1.60"/>
    </edge>
    <junction id="end" type="dead_end" x="{length:.2f}" y="0.00" incLanes="road_0" intLanes=""
              shape="{length:.2f},-3.20 {length:.2f},0.00"/>
    <junction id="start" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes=""
              shape="0.00,0.00 0.00,-3.20"/>
</net>
"""
    )
    return path


def _types(config: Config, directory: Path) -> Path:
    """The leader's vType and the followers' (their car-following model and attributes)."""
    attributes = " ".join(f'{name}="{value:g}"' for name, value in config.plant.follower_parameters)
    path = directory / "types.add.xml"
    path.write_text(
        f"""<additional>
    <vType id="leader" carFollowModel="Krauss" sigma="0" maxSpeed="60" accel="3" decel="9"
           emergencyDecel="9"/>
    <vType id="follower" carFollowModel="{config.plant.follower_model}" sigma="0" maxSpeed="60" {attributes}/>
</additional>
"""
    )
    return path


class SumoPlant:
    """The platoon as SUMO drives it, advanced one sample at a time (:class:`platoon.core.plant.Plant`'s
    interface: ``k``, ``x``, :meth:`step`, :meth:`fail_sensor`).

    Parameters
    ----------
    config : Config
        ``[plant]`` says the road and the models; ``T``, the formation and the noise as for the model plant.
    seed : int
        Seed of the measurement noise (and SUMO's own, which nothing here draws from).
    """

    _running: SumoPlant | None = None  # libsumo runs one simulation a process

    def __init__(self, config: Config, seed: int) -> None:
        self._sumo = _libsumo()
        if SumoPlant._running is not None:
            SumoPlant._running.close()
        self._config, self._n = config, config.platoon.vehicles
        self._ids = [f"v{vehicle}" for vehicle in range(1, self._n + 1)]
        self._rng = np.random.default_rng(seed)
        self._noise_std = math.sqrt(config.noise_variance)
        self._sensors = SensorFaults(
            config.faults.sensor, tuple(range(1, self._n + 1)), config.platoon.T, config.noise_variance, seed
        )
        self._files = tempfile.TemporaryDirectory(prefix="platoon-sumo-")
        directory = Path(self._files.name)
        net = (
            Path(config.plant.net)
            if config.plant.net
            else _straight_road(config.plant.road_length, config.plant.speed_limit, directory)
        )
        formation = planned_formation(config).reshape(self._n, 3)
        start = START_MARGIN - formation[-1, 0]  # the leader's road position: room for the others behind
        try:
            types = _types(config, directory)
            self._sumo.start(
                ["sumo", "-n", str(net), "-a", str(types), "--step-length", str(config.platoon.T),
                 "--seed", str(seed), "--no-step-log", "true", "--no-warnings", "true",
                 "--collision.action", "none"],
            )  # fmt: skip
            SumoPlant._running = self
            self._sumo.route.add("platoon", self._route(config.plant.route))
            for index, vehicle in enumerate(self._ids):
                self._sumo.vehicle.add(
                    vehicle,
                    "platoon",
                    typeID="leader" if index == 0 else "follower",
                    depart="0",
                    departPos=f"{formation[index, 0] + start:.3f}",
                    departSpeed=f"{config.initial.speed:.3f}",
                )
            # The leader holds its start speed while the others are put on the road behind it.
            self._sumo.vehicle.setSpeed(
                self._ids[0], leader_target(config.plant.leader_cycle, config.initial.speed, 0.0)
            )
            for _ in range(10 * self._n):  # SUMO inserts a vehicle once the one ahead has left room
                if set(self._ids) <= set(self._sumo.vehicle.getIDList()):
                    break
                self._sumo.simulationStep()
            else:
                raise SumoError(f"SUMO did not put all {self._n} vehicles on the road")
            if not config.plant.leader_cycle:
                self._sumo.vehicle.setSpeed(self._ids[0], -1)  # SUMO's to drive from here on
            # Our frame: the leader where the config plans it at the first sample.
            self._starts: dict[str, float] = {}  # where on the route each vehicle's odometer began
            self._offset = self._route_position(self._ids[0]) - config.initial.leader_position
        except self._sumo.TraCIException as error:
            self.close()
            raise SumoError(f"SUMO refused the platoon: {error}") from None
        self._gone: frozenset[int] = frozenset()
        self._leave, self._enter = defaultdict(list), defaultdict(list)
        for events, entries in ((self._leave, config.plant.leave), (self._enter, config.plant.enter)):
            for vehicle, step in entries:
                events[step].append(vehicle)
        self._time0 = self._sumo.simulation.getTime()
        self.k = 0
        self.x = self._states(np.zeros(3 * self._n))

    @property
    def gone(self) -> frozenset[int]:
        """The vehicles no longer on the road (not measured)."""
        return self._gone

    def fail_sensor(self, fault: SensorFault) -> None:
        """Vehicle ``fault.vehicle``'s sensor fails from ``fault.start`` on (a fault played live)."""
        self._sensors.add(fault)

    def step(self) -> np.ndarray:
        """Advance to sample ``k + 1`` and return the (n,) measurements ``y_k`` (NaN for a vehicle gone)."""
        sumo, config = self._sumo, self._config
        self.k += 1
        present = set(sumo.vehicle.getIDList())
        for vehicle in self._leave.get(self.k, ()):
            if self._ids[vehicle - 1] in present:
                sumo.vehicle.remove(self._ids[vehicle - 1])
        for vehicle in self._enter.get(self.k, ()):
            sumo.vehicle.add(
                self._ids[vehicle - 1],
                "platoon",
                typeID="leader" if vehicle == 1 else "follower",
                depart="now",
                departPos="last",
                departSpeed="last",
            )
        if config.plant.leader_cycle and self._ids[0] in sumo.vehicle.getIDList():
            t = self.k * config.platoon.T
            sumo.vehicle.setSpeed(
                self._ids[0], leader_target(config.plant.leader_cycle, config.initial.speed, t)
            )
        sumo.simulationStep()
        self.x = self._states(self.x)
        noise = self._noise_std * self._rng.standard_normal(self._n)
        y = self._sensors.apply(self.k, self.x[0::3] + noise)
        y[[vehicle - 1 for vehicle in self._gone]] = np.nan
        return y

    def _route(self, named: tuple[str, ...]) -> list[str]:
        """The platoon's route: ``named`` edges, SUMO's shortest way between each two (none: the
        network's first edge)."""
        sumo = self._sumo
        if not named:
            return [sumo.lane.getEdgeID(sumo.lane.getIDList()[0])]
        edges = [named[0]]
        for start, end in itertools.pairwise(named):
            way = sumo.simulation.findRoute(start, end).edges
            if not way:
                raise SumoError(f"[plant] route: no way from edge {start!r} to {end!r} on the network")
            edges += way[1:]
        return edges

    def _route_position(self, vehicle: str) -> float:
        """How far along the route ``vehicle`` is: where it began on the first edge (noted when
        first seen on the road, again after it entered it anew) plus its odometer."""
        sumo = self._sumo
        if vehicle not in self._starts:
            self._starts[vehicle] = sumo.vehicle.getLanePosition(vehicle) - sumo.vehicle.getDistance(vehicle)
        return self._starts[vehicle] + sumo.vehicle.getDistance(vehicle)

    def _states(self, before: np.ndarray) -> np.ndarray:
        """(3n,) every vehicle's ``(p, v, a)`` in our frame; one gone coasts on from ``before``."""
        sumo, present = self._sumo, set(self._sumo.vehicle.getIDList())
        x = before.copy()
        A = self._config.model.A
        for index, vehicle in enumerate(self._ids):
            if vehicle in present:
                x[3 * index : 3 * index + 3] = (
                    self._route_position(vehicle) - self._offset,
                    sumo.vehicle.getSpeed(vehicle),
                    sumo.vehicle.getAcceleration(vehicle),
                )
            else:
                self._starts.pop(vehicle, None)  # it begins anew when it enters again
                x[3 * index : 3 * index + 3] = A @ before[3 * index : 3 * index + 3]
        self._gone = frozenset(index + 1 for index, vehicle in enumerate(self._ids) if vehicle not in present)
        return x

    def close(self) -> None:
        """End SUMO's simulation (and its files)."""
        if SumoPlant._running is self:
            with contextlib.suppress(Exception):
                self._sumo.close()
            SumoPlant._running = None
        self._files.cleanup()
