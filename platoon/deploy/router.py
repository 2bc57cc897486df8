"""The Zenoh router of a platoon, run from zenoh-python (the PyPI wheel ships no zenohd).

    python -m platoon.deploy.router --listen tcp/127.0.0.1:7447 [--lease-ms 500] [--connect EP ...]
        [--mesh-links N] [--zenoh-config FILE] [--credentials router.json5]

It routes for every client of the run, and to the routers of other hosts given
with ``--connect``; with the router's file from ``platoon secrets`` it admits
only the run's roles, each to its own keys. It drops, with Zenoh's low-pass
filter, every message on a platoon key larger than any the platoon sends
(:data:`platoon.deploy.wire.MAX_PAYLOAD`), so no flood of huge payloads
reaches a process. It runs Zenoh's receive tasks on two threads more than it has
links to other routers (:func:`receive_runtime`). It exits on SIGINT or SIGTERM.

Zenoh's own log (on standard output) is off unless ``RUST_LOG`` asks for it: with
``RUST_LOG=warn`` a router that dials this one with a certificate of another CA shows as
"invalid peer certificate"; the dialer, with ``RUST_LOG=zenoh::net::runtime::orchestrator=debug``,
logs "Unable to connect to configured peer ...! received fatal alert" at each try.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import zenoh

from platoon.deploy.process_args import exit_with, int_at_least, session_arguments
from platoon.deploy.transport import (
    NO_FILES,
    SIGNAL_POLL,
    SessionFiles,
    open_router_session,
    stop_on_signals,
    zenoh_config,
)
from platoon.deploy.wire import MAX_PAYLOAD

__all__ = ["MESH_RETRY", "ROUTER_LISTENING", "SIZE_FILTER", "main", "receive_runtime"]

#: Zenoh's low-pass filter at the router: what it takes in on the platoon's keys is at most
#: ``MAX_PAYLOAD`` bytes (payload and attachment), the limit every receiver checks anyway.
SIZE_FILTER = {
    "id": "platoon-message-size",
    "flows": ["ingress"],
    "messages": ["put", "delete", "query", "reply"],
    "key_exprs": ["platoon/**"],
    "size_limit": MAX_PAYLOAD,
}


#: What the router says on stderr once Zenoh listens on every endpoint (the launcher waits for it).
ROUTER_LISTENING = "router listening on "

#: How often a router tries again to reach another host's router it lost (Zenoh's default backs
#: off to 4 s): a healed partition is noticed within a second, not four.
MESH_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def receive_runtime(mesh_links: int) -> str:
    """Zenoh's thread pools (``ZENOH_RUNTIME``, RON) of a router with ``mesh_links`` links to other routers.

    Zenoh closes a link on the receive thread that served it, and its TCP and
    TLS links linger (10 s, not configurable): closing the link to a router
    that was cut off blocks that thread until the data still unacknowledged is
    delivered, at the heal, or 10 s have passed. With Zenoh's two receive
    threads, a host cut off from the other two lost both, and its router
    routed nothing, not even between the host's own processes, until the cut
    healed. Every link to another router gets a thread of its own beyond those two.
    """
    return f"(rx: (worker_threads: {2 + mesh_links}))"


def main(
    listen: Sequence[str],
    lease_ms: int,
    peers: Sequence[str],
    files: SessionFiles = NO_FILES,
    mesh_links: int | None = None,
) -> int:
    """Route on ``listen`` (and to the routers at ``peers``) until a signal asks to stop.

    ``mesh_links`` counts the links to other routers, those at ``peers`` and
    those that will dial this one (by default only the former). A
    ``ZENOH_RUNTIME`` in the environment overrides :func:`receive_runtime`.
    """
    os.environ.setdefault("ZENOH_RUNTIME", receive_runtime(len(peers) if mesh_links is None else mesh_links))
    config = zenoh_config("router", lease_ms, listen=listen, connect=peers, files=files)
    config.insert_json5("low_pass_filter", json.dumps([SIZE_FILTER]))
    config.insert_json5("connect/retry", json.dumps(MESH_RETRY))
    with stop_on_signals() as stop, open_router_session(config, listen):
        print(ROUTER_LISTENING + ", ".join(listen), file=sys.stderr, flush=True)
        while not stop.wait(SIGNAL_POLL):  # never untimed (see SIGNAL_POLL)
            pass
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--listen", action="append", required=True, help="endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)"
    )
    parser.add_argument("--lease-ms", type=int, default=500)
    parser.add_argument("--connect", action="append", default=[], help="another host's router (repeatable)")
    parser.add_argument(
        "--mesh-links",
        type=int_at_least(0),
        help="links to other routers, dialled or dialling (default: the --connect ones)",
    )
    session_arguments(parser)
    arguments = parser.parse_args()
    if "RUST_LOG" in os.environ:
        zenoh.init_log_from_env_or("error")
    base = arguments.zenoh_config or os.environ.get("ZENOH_CONFIG")
    files = SessionFiles(Path(base) if base else None, arguments.credentials)
    exit_with(
        "router",
        lambda: main(arguments.listen, arguments.lease_ms, arguments.connect, files, arguments.mesh_links),
    )
