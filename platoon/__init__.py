"""Distributed observer for a platoon of connected vehicles, one OS process per vehicle over Zenoh.

The code is in four layers, each importing only the layers before it
(``tests/test_layers.py`` holds them to that):

1. :mod:`platoon.core`, the numerical core: model, network, observer step,
   plant, gain design, config, simulation. Numpy in, numpy out; no Zenoh.
2. :mod:`platoon.deploy`, the deployment: wire format and keys, Zenoh
   sessions, router, launcher, compose file, scenarios, process arguments.
3. The processes: ``vehicle_agent``, ``plant_sim`` and ``platoon_logger``
   (which also replays, reports and exports what it recorded).
4. The command line, :mod:`platoon.cli`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("platoon-observer")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"
