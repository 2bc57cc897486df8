"""One vehicle of the platoon as its own process.

    python -m vehicle_agent --config C --run RUN --id I --gains DIR [--connect EP] [--pace P]

It loads ONLY ``DIR/vehicle-<I>.msgpack``, talks to its neighbours over Zenoh
and ends on the plant's stop message, SIGINT or SIGTERM.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from platoon.core.config import Config
from platoon.core.gainfile import load_monitor_model, load_vehicle_gains
from platoon.core.plant import planned_formation
from platoon.deploy.news import news_keys
from platoon.deploy.process_args import (
    exit_with,
    freeze_startup_heap,
    load_process_config,
    parse_loss,
    process_parser,
    setup_logging,
)
from platoon.deploy.transport import NO_FILES, LivelinessWatch, SessionFiles, open_node, stop_on_signals
from platoon.deploy.wire import Keys
from vehicle_agent.agent import VehicleAgent

__all__ = ["main"]

log = logging.getLogger("platoon")


def main(
    config: Config,
    run: str,
    vehicle: int,
    gains: Path,
    connect: Sequence[str],
    pace: str,
    files: SessionFiles = NO_FILES,
) -> int:
    """Run vehicle ``vehicle`` until the plant stops; returns the exit status."""
    book = load_vehicle_gains(gains, vehicle, config.model)
    monitor = load_monitor_model(gains, vehicle) if config.monitor.enabled and config.exchanges == 1 else None
    prior = planned_formation(config)
    lockstep = pace == "lockstep"
    wait = config.deployment.step_timeout if lockstep else config.deployment.deadline
    round_wait = config.deployment.step_timeout if lockstep else config.deployment.round_deadline
    signed = config.exchanges > 1 and files.credentials is not None
    news = news_keys(files.credentials, run) if signed else None
    keys = Keys(run)
    with (
        stop_on_signals() as stop,
        open_node(
            keys, f"vehicle-{vehicle}", config.zenoh, connect, config.deployment.startup_timeout, files, stop
        ) as node,
    ):
        node.count_rejections_on(
            frozenset(keys.link(j, vehicle) for j in config.network.in_neighbors(vehicle) if j != vehicle)
        )
        watch = LivelinessWatch(node.session, keys)
        # The tokens already declared arrive as the watch's history: wait for them before the first step.
        if watch.wait_for({"plant"}, config.deployment.startup_timeout, stop):
            log.debug("the plant is alive")
        agent = VehicleAgent(node, config, book, prior, watch, wait, lockstep, round_wait, news, monitor)
        for key in (
            keys.meas(vehicle),
            keys.links_to(vehicle),
            keys.stop,
            keys.all_announcements,
            keys.all_alarms,
            keys.fault,
        ):
            node.subscribe(key, agent.on_message)
        freeze_startup_heap()
        links = (keys.link(vehicle, dst) for dst in config.network.out_neighbors(vehicle))
        node.announce([*links, *keys.reports(vehicle)])
        # Only once announced: on a change the vehicle may declare itself ready, which must not
        # come before its publishers and its token (the run loop sees what changed before).
        watch.listen(agent.on_liveliness)
        agent.run(stop)
        watch.undeclare()
    return 0


if __name__ == "__main__":
    parser = process_parser(__doc__.splitlines()[0])
    parser.add_argument("--id", type=int, required=True, help="this vehicle's id (1-based)")
    parser.add_argument("--gains", type=Path, required=True, help="gain book directory")
    parser.add_argument(
        "--loss",
        type=parse_loss,
        action="append",
        default=[],
        metavar="SRC:DST:P[:P_BAD]",
        help="packet loss on a link, on top of the config's (repeatable)",
    )
    args = parser.parse_args()
    setup_logging(f"vehicle-{args.id}", args.log_level)
    config = load_process_config(args, f"vehicle-{args.id}")
    config = replace(config, faults=replace(config.faults, loss=config.faults.loss + tuple(args.loss)))
    if args.id not in config.network.vehicles:
        print(f"vehicle-{args.id}: error: no vehicle {args.id} in {args.config}", file=sys.stderr)
        sys.exit(2)
    exit_with(
        f"vehicle-{args.id}",
        lambda: main(config, args.run, args.id, args.gains, args.connect, args.pace, args.session_files),
    )
