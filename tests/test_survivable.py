import subprocess
import sys

import pytest

from platoon.core.config import load_config
from platoon.core.graph import Network
from platoon.core.model import VehicleModel
from platoon.core.survivable import check_network, circulant, ring_with_chords
from tests.conftest import PAPER

MODEL = VehicleModel(T=0.1, tau=0.5)


def test_paper_network_survives_any_single_failure_but_not_every_double():
    report = check_network(load_config(PAPER).network, MODEL)
    assert (report.node_connectivity, report.link_connectivity) == (2, 2)
    assert all(len(failure) == 2 for failure in report.breaking_links)
    assert ((1, 2), (3, 2)) in report.breaking_links  # vehicle 2 then only hears... nobody
    assert report.breaking_vehicles == [(1, 3), (2, 4)]
    assert report.fixed_mode_failures == []


def test_a_ring_breaks_at_every_link():
    ring = Network((1, 2, 3), ((1, 2), (2, 3), (3, 1)))
    report = check_network(ring, MODEL, depth=1)
    assert report.breaking_links == [((1, 2),), ((2, 3),), ((3, 1),)]


def _platoon(*arguments: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "platoon.cli", *arguments], capture_output=True, text=True, check=False
    )


def test_network_commands(tmp_path):
    out = tmp_path / "k2.toml"
    done = _platoon("network", "design", "--vehicles", "6", "--kappa", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert load_config(out).network.node_connectivity() == 2
    done = _platoon("network", "check", str(out))
    assert "node connectivity 2, link connectivity 2" in done.stdout
    assert "vehicle failures (1 or 2) that break strong connectivity:" in done.stdout
    done = _platoon("network", "design", "--vehicles", "3", "--kappa", "3", "--out", str(out))
    assert done.returncode == 2 and "Traceback" not in done.stderr and "kappa must be in 1..2" in done.stderr


@pytest.mark.parametrize("family", [ring_with_chords, circulant])
@pytest.mark.parametrize("n", [5, 8, 16])
def test_the_benchmark_networks_are_strongly_connected_without_self_loops(family, n):
    links = family(n)
    assert links == sorted(links) and len({tuple(link) for link in links}) == len(links)
    assert all(src != dst and 1 <= src <= n and 1 <= dst <= n for src, dst in links)
    assert Network(tuple(range(1, n + 1)), tuple(tuple(link) for link in links)).is_strongly_connected()


def test_a_ring_with_chords_has_three_out_links_per_vehicle():
    links = ring_with_chords(8)
    assert len(links) == 3 * 8 and [1, 2] in links and [2, 1] in links and [1, 3] in links
