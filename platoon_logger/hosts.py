"""Which hosts the logger's side of a run can reach, as the liveliness tokens tell it.

Over several hosts a host is cut off (a partition, or a host that died with
all its processes) when none of its processes' tokens is left while the run
goes on; it is back when one returns. The logger writes each change into its
MCAP file on :data:`HOSTS_TOPIC`, a channel of its own outside the run's key
space (no message on the bus can forge one), as JSON: ``{"host", "reachable",
"k"}``, ``k`` the last step of the plant the logger had heard.
"""

from __future__ import annotations

import json
import time
from collections.abc import Set
from dataclasses import dataclass

from platoon.core.config import Config
from platoon.deploy.layout import sensor_roles
from platoon_logger.mcap_log import LOGGER_MARKS, Record

__all__ = ["HOSTS_TOPIC", "HostMark", "HostWatch", "decode_mark"]

#: The MCAP channel of the logger's marks of hosts lost and back (nobody else can publish on it).
HOSTS_TOPIC = LOGGER_MARKS + "hosts"


@dataclass(frozen=True)
class HostMark:
    """Host ``host`` became unreachable (``reachable`` False) or reachable again, after step ``k``."""

    host: str
    reachable: bool
    k: int


def decode_mark(record: Record) -> HostMark:
    """The mark a record on :data:`HOSTS_TOPIC` holds."""
    data = json.loads(record.data)
    return HostMark(str(data["host"]), bool(data["reachable"]), int(data["k"]))


class HostWatch:
    """Follows the live roles and says when a host other than the logger's is cut off or back."""

    def __init__(self, config: Config) -> None:
        sensors = {role.removeprefix("sensors-"): role for role in sensor_roles(config)}
        self._roles = {
            host.name: frozenset(host.roles) | ({sensors[host.name]} if host.name in sensors else set())
            for host in config.hosts
            if "logger" not in host.roles
        }
        self._seen: set[str] = set()  # hosts whose processes the logger has heard
        self._cut_off: set[str] = set()

    def marks(self, alive: Set[str], k: int) -> list[Record]:
        """Records of the changes since the last call, given the roles ``alive`` now and the step."""
        changes = []
        for host, roles in self._roles.items():
            here = bool(roles & alive)
            if here:
                self._seen.add(host)
            if host not in self._seen or here == (host not in self._cut_off):
                continue
            (self._cut_off.discard if here else self._cut_off.add)(host)
            payload = json.dumps({"host": host, "reachable": here, "k": k}).encode()
            changes.append(Record(HOSTS_TOPIC, time.time_ns(), payload))
        return changes
