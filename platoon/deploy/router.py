"""The Zenoh router of a platoon, run from zenoh-python (the PyPI wheel ships no zenohd).

    python -m platoon.deploy.router --listen tcp/127.0.0.1:7447 [--lease-ms 500] [--connect EP ...]

It routes for every client of the run, and to the routers of other hosts given
with ``--connect``; it exits on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from platoon.deploy.transport import stop_on_signals, zenoh_config

__all__ = ["main"]


def main(listen: str, lease_ms: int, peers: list[str]) -> int:
    """Route on ``listen`` (and to the routers at ``peers``) until a signal asks to stop."""
    config = zenoh_config("router", lease_ms, listen=[listen], connect=peers)
    with stop_on_signals() as stop, zenoh.open(config):
        print(f"router listening on {listen}", file=sys.stderr, flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--listen", required=True, help="endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--lease-ms", type=int, default=500)
    parser.add_argument("--connect", action="append", default=[], help="another host's router (repeatable)")
    arguments = parser.parse_args()
    sys.exit(main(arguments.listen, arguments.lease_ms, arguments.connect))
