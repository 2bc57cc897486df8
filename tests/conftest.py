"""Shared fixtures: a fast variant of the paper config and its gain book, designed once."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from platoon.core.config import Config, dump_toml, load_config, parse_config
from platoon.core.gainbook import load_vehicle_gains, write_gain_book
from platoon.core.simulation import SimulationResult, simulate

REPO = Path(__file__).resolve().parent.parent
PAPER = REPO / "configs" / "paper.toml"


def paper_data(**overrides) -> dict:
    """The paper config as parsed TOML; a dict override updates a section, anything else sets a key."""
    data = tomllib.loads(PAPER.read_text())
    for key, value in overrides.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    return data


def write_toml(path: Path, data: dict) -> Path:
    """Write config data as a TOML file."""
    path.write_text(dump_toml(data))
    return path


def simulated_reference(
    config_path: Path, gains: Path, steps: int, seed: int = 7
) -> tuple[Config, SimulationResult]:
    """The config at ``config_path`` and the in-process simulation of its nominal gains: what a
    lockstep run of the processes must reproduce."""
    config = load_config(config_path)
    observers = {v: load_vehicle_gains(gains, v, config.model)["nominal"] for v in config.network.vehicles}
    return config, simulate(config, observers, steps, seed)


#: The paper setup with the default design (h2, per-target weights): a fraction of a second.
FAST_DESIGN = {"method": "h2"}
#: The paper's method, stability only (alpha = 1): one or two SDPs per scenario.
CCL_DESIGN = {"alpha": 1.0, "max_iterations": 10}


@pytest.fixture(scope="session")
def fast_config() -> Config:
    return parse_config(paper_data(design=FAST_DESIGN, name="fast"), "fast.toml")


@pytest.fixture(scope="session")
def fast_config_path(tmp_path_factory) -> Path:
    return write_toml(
        tmp_path_factory.mktemp("config") / "fast.toml", paper_data(design=FAST_DESIGN, name="fast")
    )


@pytest.fixture(scope="session")
def fast_gain_book(fast_config, tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("gains")
    write_gain_book(fast_config, directory, workers=2)
    return directory


@pytest.fixture(scope="session")
def ccl_gain_book(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("ccl-gains")
    write_gain_book(parse_config(paper_data(design=CCL_DESIGN, name="ccl"), "ccl.toml"), directory, workers=2)
    return directory
