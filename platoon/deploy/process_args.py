"""Command-line arguments shared by the platoon's processes (plant, vehicles, logger).

Each process's ``__main__`` parses its arguments with :func:`process_parser`,
then calls :func:`load_process_config`, which turns a user's mistake into one
line on stderr and exit status 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from platoon.core.config import Config, ConfigError, LinkLoss, load_config
from platoon.core.errors import PlatoonError
from platoon.deploy.transport import SessionFiles, StoppedBeforeOpen, check_endpoints
from platoon.deploy.wire import validate_run_name

__all__ = [
    "LOG_LEVELS",
    "PACES",
    "exit_before_open",
    "exit_with",
    "freeze_startup_heap",
    "int_at_least",
    "load_process_config",
    "parse_loss",
    "plant_arguments",
    "plant_run",
    "process_parser",
    "run_name_argument",
    "session_arguments",
    "session_files",
    "setup_logging",
]

#: Log levels a process takes (``--log-level``), most verbose first; ``platoon -v``/``-q`` picks one.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
#: ``lockstep``: the plant waits for every live vehicle each step; ``realtime``: one step every T.
PACES = ("lockstep", "realtime")


def int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type for an integer of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return parse


def run_name_argument(text: str) -> str:
    """argparse type for a run name: safe inside a key expression."""
    try:
        return validate_run_name(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def parse_loss(text: str) -> LinkLoss:
    """``SRC:DST:P`` (Bernoulli) or ``SRC:DST:P:P_BAD`` (Gilbert-Elliott) as a :class:`LinkLoss`."""
    parts = text.split(":")
    try:
        if len(parts) not in (3, 4):
            raise ValueError
        src, dst = int(parts[0]), int(parts[1])
        p, p_bad = float(parts[2]), float(parts[3]) if len(parts) == 4 else 0.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not SRC:DST:P or SRC:DST:P:P_BAD") from None
    if not (0 <= p <= 1 and 0 <= p_bad <= 1):
        raise argparse.ArgumentTypeError(f"{text!r}: probabilities must lie in [0, 1]")
    return LinkLoss(src, dst, p, p_bad)


def session_arguments(parser: argparse.ArgumentParser) -> None:
    """``--zenoh-config FILE`` and ``--credentials FILE``, as every process and the router take them."""
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        help="Zenoh JSON5 config to start from (default: $ZENOH_CONFIG, else [zenoh] config)",
    )
    parser.add_argument(
        "--credentials", type=Path, help="this role's file from `platoon secrets` (auth and tls modes)"
    )


def process_parser(description: str) -> argparse.ArgumentParser:
    """A parser with ``--config``, ``--run``, ``--connect``, ``--pace`` and the session's files."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", type=Path, required=True, help="TOML config file")
    parser.add_argument("--run", type=run_name_argument, required=True, help="run name (part of every key)")
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="router endpoint (repeatable; default: [zenoh] router of the config)",
    )
    parser.add_argument("--pace", choices=PACES, default="lockstep")
    session_arguments(parser)
    parser.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default="INFO",
        help="least severe log lines written (default: INFO)",
    )
    return parser


def plant_arguments(parser: argparse.ArgumentParser) -> None:
    """``--steps`` and ``--seed``: the run of the plant, as the plant and the hosts' sensors replay it."""
    parser.add_argument("--steps", type=int, help="samples to run (default: [simulation] steps)")
    parser.add_argument("--seed", type=int, help="plant seed (default: the config's)")


def plant_run(args: argparse.Namespace, config: Config) -> tuple[int, int]:
    """The ``(steps, seed)`` of :func:`plant_arguments`, the config's where not given."""
    return args.steps or config.simulation.steps, config.seed if args.seed is None else args.seed


def load_process_config(args: argparse.Namespace, role: str) -> Config:
    """Load ``args.config`` (and check its endpoints and security) or exit with status 2 and one line.

    Sets ``args.connect`` to the config's router when none was given, and
    ``args.session_files`` to the process's :class:`SessionFiles`.
    """
    try:
        config = load_config(args.config)
        check_endpoints(config)
        args.session_files = session_files(args, config, role)
    except ConfigError as error:
        print(f"{role}: error: {error}", file=sys.stderr)
        sys.exit(2)
    if args.connect is None:
        args.connect = [config.zenoh.router]
    return config


def session_files(args: argparse.Namespace, config: Config, role: str) -> SessionFiles:
    """The Zenoh config (``--zenoh-config``, else ``$ZENOH_CONFIG``, else ``[zenoh] config``) and credentials.

    Raises
    ------
    ConfigError
        The config's security mode asks for credentials and none were given.
    """
    base = args.zenoh_config or os.environ.get("ZENOH_CONFIG") or config.zenoh.config or None
    if config.security.mode != "open" and args.credentials is None:
        raise ConfigError(
            f"[security] mode is '{config.security.mode}': {role} needs --credentials FILE (its file from"
            " `platoon secrets CONFIG --out DIR`), or set mode = 'open'"
        )
    return SessionFiles(Path(base) if base else None, args.credentials)


def setup_logging(role: str, level: str = "INFO") -> None:
    """Log lines of ``level`` and above on stderr, prefixed with the time and the process's role."""
    logging.basicConfig(
        level=level, format=f"%(asctime)s {role} %(levelname)s %(message)s", stream=sys.stderr
    )


def exit_with(role: str, main: Callable[[], int]) -> None:
    """Exit with ``main()``'s status; a :class:`PlatoonError` (no router, no gain book...) is one line and
    status 1; a stop before the session opened is status 0, as any other stop."""
    try:
        status = main()
    except PlatoonError as error:
        print(f"{role}: error: {error}", file=sys.stderr)
        status = 1
    except StoppedBeforeOpen as stopped:
        logging.getLogger("platoon").info("%s", stopped)
        exit_before_open(0)
    sys.exit(status)


def exit_before_open(status: int) -> NoReturn:
    """End the process with ``status`` now: it stopped while its session was still opening.

    Not through the interpreter's shutdown: should ``zenoh.open``, still running
    on its own thread, return during it, Python 3.11 ends that thread under
    Rust's frames and the process aborts ("FATAL: exception not rethrown",
    status 134; 3 exits in 10 did so, timed to meet the open's end). What the
    process logged and printed is flushed first.
    """
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def freeze_startup_heap() -> None:
    """Exempt what the process built to start (modules, config, gain book) from garbage collection.

    Call once, when the process is set up and about to go live. Those objects
    live as long as the process, yet each full collection walks all of them:
    25-30 ms of CPU in a vehicle (40,000 objects, most of them networkx's and
    numpy's functions). All vehicles allocate alike, so they ran that collection
    at the same sample (a kill's switch tipped it), and 31 of them on two cores
    stalled a 32-vehicle platoon for a second. Frozen, a collection walks only
    what was allocated since.
    """
    gc.collect()  # garbage of the start-up is freed, not frozen
    gc.freeze()
