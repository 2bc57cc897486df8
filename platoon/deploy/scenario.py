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

Actions on processes: ``kill`` (SIGKILL), ``stop`` (SIGSTOP: a hung vehicle),
``cont`` (SIGCONT), ``restart`` (start the vehicle's process again: a rejoin).
Actions on links travel as fault messages to the sender.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from platoon.core.config import Config, ConfigError

__all__ = ["LINK_ACTIONS", "PROCESS_ACTIONS", "Event", "load_scenario"]

PROCESS_ACTIONS = ("kill", "stop", "cont", "restart")
LINK_ACTIONS = ("link-down", "link-up", "loss")


@dataclass(frozen=True)
class Event:
    """One timed event: at plant step ``step``, do ``action`` to a vehicle or a link."""

    step: int
    action: str
    vehicle: int | None = None
    link: tuple[int, int] | None = None
    p: float = 0.0
    p_bad: float = 0.0

    def describe(self) -> str:
        target = (
            f"vehicle {self.vehicle}"
            if self.vehicle is not None
            else f"link {self.link[0]} -> {self.link[1]}"
        )
        loss = f" (p = {self.p}, p_bad = {self.p_bad})" if self.action == "loss" else ""
        return f"step {self.step}: {self.action} {target}{loss}"


def _event(source: str, index: int, raw: Any, config: Config) -> Event:
    where = f"{source}: event {index + 1}"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table")
    action, step = raw.get("action"), raw.get("step")
    allowed = (
        {"step", "action", "vehicle"}
        if action in PROCESS_ACTIONS
        else {"step", "action", "link", "p", "p_bad"}
    )
    if action not in PROCESS_ACTIONS + LINK_ACTIONS:
        raise ConfigError(f"{where}: 'action' must be one of {', '.join(PROCESS_ACTIONS + LINK_ACTIONS)}")
    if sorted(set(raw) - allowed):
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(set(raw) - allowed))} for {action!r}")
    if not isinstance(step, int) or isinstance(step, bool) or step < 1:
        raise ConfigError(f"{where}: 'step' must be an integer >= 1")
    if action in PROCESS_ACTIONS:
        vehicle = raw.get("vehicle")
        if vehicle not in config.network.vehicles:
            raise ConfigError(f"{where}: 'vehicle' must be one of {list(config.network.vehicles)}")
        return Event(step, action, vehicle=vehicle)
    link = raw.get("link")
    if not isinstance(link, list) or tuple(link) not in config.links:
        raise ConfigError(f"{where}: 'link' must be a link of the network, got {link!r}")
    p, p_bad = raw.get("p", 0.0), raw.get("p_bad", 0.0)
    for name, value in (("p", p), ("p_bad", p_bad)):
        if not isinstance(value, int | float) or isinstance(value, bool) or not 0 <= value <= 1:
            raise ConfigError(f"{where}: '{name}' must be a probability in [0, 1]")
    return Event(step, action, link=(link[0], link[1]), p=float(p), p_bad=float(p_bad))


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
