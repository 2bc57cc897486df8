import subprocess
import sys

import pytest

from platoon.core.config import SCHEMA, ConfigError, load_config, parse_config
from tests.conftest import PAPER, paper_data, write_toml


def test_paper_config_is_the_papers_setup():
    config = load_config(PAPER)
    assert config.platoon.vehicles == 4
    assert (config.platoon.T, config.platoon.tau, config.platoon.D, config.platoon.h) == (0.1, 0.5, 5.0, 1.0)
    assert config.noise_variance == 0.04
    assert (1, 3) in config.links
    assert config.network.is_strongly_connected()


def test_schema_and_settings_agree():
    config = load_config(PAPER).to_dict()
    assert set(SCHEMA) <= set(config)
    for section, keys in SCHEMA.items():
        assert set(config[section]) == set(keys), section


def test_round_trip_through_to_dict():
    config = load_config(PAPER)
    assert parse_config(config.to_dict()) == config


def _with(section, **values):
    return paper_data(**{section: values})


def _without(section, key):
    data = paper_data()
    del data[section][key]
    return data


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_with("platoon", speed=3), r"\[platoon\] unknown key\(s\) speed"),
        ({**paper_data(), "colour": "red"}, r"unknown key\(s\) colour"),
        (_with("platoon", T=-0.1), r"'T' must be > 0 \(got -0.1\)"),
        (_with("platoon", tau=0), r"'tau' must be > 0"),
        (_with("platoon", T="fast"), r"'T' must be a number, got 'fast'"),
        (_with("platoon", vehicles=4.5), r"'vehicles' must be an integer"),
        (_with("platoon", vehicles=True), r"'vehicles' must be an integer"),
        (_without("platoon", "tau"), r"missing required key 'tau'"),
        (_with("sensing", noise_variance=0), r"'noise_variance' must be > 0"),
        (_with("network", links=[[1, 2], [2, 5]]), r"vehicle id 5 is out of range 1..4"),
        (_with("network", links=[[0, 1], [1, 0]]), r"vehicle id 0 is out of range"),
        (_with("network", links=[[1, 2], [2, 1], [1, 2]]), r"duplicate link 1 -> 2"),
        (_with("network", links=[[1, 2, 3]]), r"each link must be \[src, dst\]"),
        (_with("network", links=[[1, 1]]), r"self loop"),
        (
            _with("network", links=[[1, 2], [2, 3], [3, 4]]),
            r"not strongly connected: vehicle\(s\) 1 cannot be reached from vehicle 2",
        ),
        (_with("design", alpha=1.5), r"'alpha' must be in \(0, 1\]"),
        (_with("design", solver="MOSEK"), r"'solver' must be 'SCS' or 'CLARABEL'"),
        (_with("design", consensus="median"), r"'consensus' must be 'average', 'shared', 'per-target'"),
        (_with("design", method="ccl", consensus="shared"), r"consensus 'shared' needs method 'h2'"),
        (_with("initial", std=[1, 2]), r"'std' must be three numbers"),
        (_with("simulation", steps=10, steady_from=10), r"'steady_from' \(10\) must be below 'steps'"),
        ({**paper_data(), "platoon": 4}, r"\[platoon\] must be a table"),
    ],
)
def test_each_bad_config_names_its_mistake(data, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(data, "bad.toml")


def test_a_bidirectional_path_is_strongly_connected_and_accepted():
    links = [[1, 2], [2, 3], [3, 4], [4, 3], [3, 2], [2, 1]]
    assert parse_config(_with("network", links=links)).network.link_connectivity() == 1


def test_unreadable_files_give_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[platoon\nvehicles = 4\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)


def test_cli_reports_a_bad_config_without_traceback(tmp_path):
    path = write_toml(tmp_path / "bad.toml", _with("platoon", T=-1.0))
    done = subprocess.run(
        [sys.executable, "-m", "platoon.cli", "design", str(path), "--out", str(tmp_path / "g")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert done.stderr.strip() == f"platoon: error: {path}: [platoon] 'T' must be > 0 (got -1.0)"
