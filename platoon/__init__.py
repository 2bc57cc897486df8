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

__all__ = ["__version__", "versions"]

#: The distributions whose versions decide what a run does and records, ours first.
_DISTRIBUTIONS = (
    "platoon-observer",
    "eclipse-zenoh",
    "msgpack",
    "rerun-sdk",
    "mcap",
    "numpy",
    "scipy",
    "cvxpy",
)


def __getattr__(name: str) -> str:
    # Looked up when asked, not at import: importlib.metadata would cost every process's start.
    if name == "__version__":
        return _version_of("platoon-observer")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _version_of(distribution: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(distribution)
    except PackageNotFoundError:  # a source tree that was never installed, say
        return "unknown"


def versions() -> dict[str, str]:
    """Distribution -> installed version, for the project and what it runs on (MCAP metadata, summaries)."""
    return {distribution: _version_of(distribution) for distribution in _DISTRIBUTIONS}
