"""Timed failure scenarios (``configs/scenarios/*.toml``) that ``platoon up --scenario`` plays.

A scenario is a list of events, each at a plant step::

    [[event]]
    step = 200
    action = "kill"        # SIGKILL the vehicle's process (node failure)
    vehicle = 3

    [[event]]
    step = 100
    action = "link-down"   # cut a link; "link-up" restores it
    link = [1, 3]

    [[event]]
    step = 50
    action = "loss"        # packet loss on a link: Bernoulli p, or Gilbert-Elliott with p_bad
    link = [1, 2]
    p = 0.2

    [[event]]
    step = 60
    action = "delay"       # one-way delay on a link [ms], with Gaussian jitter (0: none)
    link = [2, 3]
    ms = 20
    jitter_ms = 5

    [[event]]
    step = 300
    action = "host-down"   # cut a host off the others (its network device down); "host-up" heals
    host = "c"

    [[event]]
    step = 150
    action = "sensor"      # vehicle 3's sensor fails: bias, drift, stuck, spikes or noise
    vehicle = 3            # (size, and optionally steps and probability, as in [faults] sensor)
    kind = "bias"
    size = 1.0

Actions on processes: ``kill`` (SIGKILL), ``stop`` (SIGSTOP: a hung vehicle),
``cont`` (SIGCONT), ``restart`` (start the vehicle's process again: a rejoin).
Actions on links travel as fault messages to the sender. Actions on hosts need
the emulated hosts of a ``[hosts]`` layout (``platoon up`` as root); the launcher
plays them, like the process events, when the plant reaches their step. A sensor fault is the
plant's (and over several hosts each host's sensors'): its ``step`` is the fault's first.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from platoon.core.config import Config, ConfigError
from platoon.core.misbehaviour import MisbehaviourError, SensorFault

__all__ = ["HOST_ACTIONS", "LINK_ACTIONS", "PROCESS_ACTIONS", "Event", "load_scenario"]

PROCESS_ACTIONS = ("kill", "stop", "cont", "restart")
LINK_ACTIONS = ("link-down", "link-up", "loss", "delay")
HOST_ACTIONS = ("host-down", "host-up")
#: The keys an event of each kind of action may have.
_EVENT_KEYS = {
    **{action: {"step", "action", "vehicle"} for action in PROCESS_ACTIONS},
    **{action: {"step", "action", "link"} for action in ("link-down", "link-up")},
    "loss": {"step", "action", "link", "p", "p_bad"},
    "delay": {"step", "action", "link", "ms", "jitter_ms"},
    **{action: {"step", "action", "host"} for action in HOST_ACTIONS},
    "sensor": {"step", "action", "vehicle", "kind", "size", "steps", "probability"},
}


@dataclass(frozen=True)
class Event:
    """One timed event: at plant step ``step``, do ``action`` to a vehicle, a link or a host."""

    step: int
    action: str
    vehicle: int | None = None
    link: tuple[int, int] | None = None
    p: float = 0.0
    p_bad: float = 0.0
    ms: float = 0.0
    jitter_ms: float = 0.0
    host: str | None = None
    sensor: SensorFault | None = None  # a sensor fault from ``step`` on, which the plant plays

    def describe(self) -> str:
        if self.sensor is not None:
            s = self.sensor
            return f"step {self.step}: vehicle {s.vehicle}'s sensor: {s.kind} {s.size:g}"
        if self.vehicle is not None:
            target = f"vehicle {self.vehicle}"
        elif self.host is not None:
            target = f"host {self.host}"
        else:
            target = f"link {self.link[0]} -> {self.link[1]}"
        details = {
            "loss": f" (p = {self.p}, p_bad = {self.p_bad})",
            "delay": f" ({self.ms} ms, jitter {self.jitter_ms} ms)",
        }
        return f"step {self.step}: {self.action} {target}{details.get(self.action, '')}"


def _event(source: str, index: int, raw: Any, config: Config) -> Event:
    where = f"{source}: event {index + 1}"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table")
    action, step = raw.get("action"), raw.get("step")
    if action not in _EVENT_KEYS:
        raise ConfigError(f"{where}: 'action' must be one of {', '.join(_EVENT_KEYS)}")
    unknown = sorted(set(raw) - _EVENT_KEYS[action])
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} for {action!r}")
    if not isinstance(step, int) or isinstance(step, bool) or step < 1:
        raise ConfigError(f"{where}: 'step' must be an integer >= 1")
    if action in PROCESS_ACTIONS:
        vehicle = raw.get("vehicle")
        if vehicle not in config.network.vehicles:
            raise ConfigError(f"{where}: 'vehicle' must be one of {list(config.network.vehicles)}")
        return Event(step, action, vehicle=vehicle)
    if action == "sensor":
        if raw.get("vehicle") not in config.network.vehicles:
            raise ConfigError(f"{where}: 'vehicle' must be one of {list(config.network.vehicles)}")
        try:
            return Event(step, action, sensor=SensorFault.from_dict(raw, where))
        except (MisbehaviourError, TypeError, ValueError) as error:
            raise ConfigError(f"{source}: {error}") from None
    if action in HOST_ACTIONS:
        hosts = [host.name for host in config.hosts]
        if raw.get("host") not in hosts:
            named = (
                f"one of {', '.join(hosts)}" if hosts else "a host of the config's [hosts], which has none"
            )
            raise ConfigError(f"{where}: 'host' must be {named}")
        return Event(step, action, host=raw["host"])
    link = raw.get("link")
    if not isinstance(link, list) or tuple(link) not in config.links:
        raise ConfigError(f"{where}: 'link' must be a link of the network, got {link!r}")
    numbers = {}
    for name, low, high in (("p", 0, 1), ("p_bad", 0, 1), ("ms", 0, 60_000), ("jitter_ms", 0, 60_000)):
        value = raw.get(name, 0.0)
        if not isinstance(value, int | float) or isinstance(value, bool) or not low <= value <= high:
            raise ConfigError(f"{where}: '{name}' must be a number in [{low}, {high}]")
        numbers[name] = float(value)
    return Event(step, action, link=(link[0], link[1]), **numbers)


def load_scenario(path: str | Path, config: Config) -> list[Event]:
    """Read and check a scenario file against ``config``; events sorted by step.

    Raises
    ------
    ConfigError
        Unreadable file, unknown keys or actions, vehicles or links not in the network.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scenario file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: not a readable TOML file ({error})") from None
    unknown = sorted(set(data) - {"description", "event"})
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)}; known: description, event")
    events = [_event(str(path), i, raw, config) for i, raw in enumerate(data.get("event", []))]
    return sorted(events, key=lambda event: event.step)
