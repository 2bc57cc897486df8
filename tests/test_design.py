"""Gain design: the CCL result, the gain book files, fixed modes, random networks."""

import json
import re
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from platoon.cli import ensure_gain_book
from platoon.core.ccl import design_ccl, design_ccl_per_target
from platoon.core.config import load_config, parse_config
from platoon.core.estimation import RHO_TOLERANCE, ErrorModel, FixedModeError
from platoon.core.gainbook import (
    GAINS_FORMAT,
    GainBookError,
    design_rhos,
    design_scenario,
    gain_file,
    is_current,
    load_vehicle_gains,
    read_design,
    renamed_design,
)
from platoon.core.graph import Network, automorphisms, failure_scenarios, first_targets
from platoon.core.h2 import design_h2
from platoon.core.model import VehicleModel
from platoon.core.netdesign import directed_circulant
from tests.conftest import CCL_DESIGN, FAST_DESIGN, PAPER, paper_data, write_toml
from tests.test_graph import PAPER_RENAMED

MODEL = VehicleModel(T=0.1, tau=0.5)
NETWORK = load_config(PAPER).network


@pytest.mark.parametrize("book", ["fast_gain_book", "ccl_gain_book"])
def test_every_scenario_of_the_paper_is_stable(book, request):
    book_dir = request.getfixturevalue(book)
    design = read_design(book_dir)
    ids = [s["id"] for s in design["scenarios"]]
    assert ids[0] == "nominal" and "link-1-3" in ids and "node-3" in ids and len(ids) == 14
    for record in design["scenarios"]:
        assert record["rho"] < 1.0 - RHO_TOLERANCE, record["id"]
        assert record["strongly_connected"]
        # The fixed-mode check ran with the structure of the methods' gains: separable, both.
        assert record["fixed_modes"] == {"gains": "separable", "trials": 3, "unmoved": 0}
        # Per vehicle a row per in-neighbour, a column per target: each target's weights sum to 1,
        # and they are the ones the vehicle's gain file holds.
        assert len(record["W"]) == len(record["vehicles"])
        for vehicle, rows in zip(record["vehicles"], record["W"], strict=True):
            np.testing.assert_allclose(np.sum(rows, axis=0), 1.0)
            entry = msgpack.unpackb(gain_file(book_dir, vehicle).read_bytes())["scenarios"][record["id"]]
            assert entry["weights"] == rows


@pytest.mark.parametrize("book", ["fast_gain_book", "ccl_gain_book"])
def test_rho_recomputed_from_the_vehicle_files_alone(book, request):
    """Ahat = (I - blockdiag(K_i) D_C) M, built here without the package's helpers.

    ``M`` holds ``w^m_ij A`` where vehicle i's estimate of m meets j's (the paper's
    ``W kron A_g`` when the weights are the same for every m).
    """
    directory = request.getfixturevalue(book)
    A = np.array([[1, 0.1, 0], [0, 1, 0.1], [0, 0, 0.8]])
    for record in read_design(directory)["scenarios"]:
        vehicles = record["vehicles"]
        n, N = len(vehicles), 3 * len(vehicles)
        blocks, D_blocks = [], []
        M = np.zeros((n * N, n * N))
        for i, vehicle in enumerate(vehicles):
            payload = msgpack.unpackb(gain_file(directory, vehicle).read_bytes())
            entry = payload["scenarios"][record["id"]]
            assert entry["vehicles"] == vehicles
            blocks.append(np.frombuffer(entry["K"], dtype="<f8").reshape(N, N))
            D = np.zeros((N, N))
            for sender, weights in zip(entry["in_neighbors"], entry["weights"], strict=True):
                j = vehicles.index(sender)
                D[3 * j, 3 * j] = 1.0
                for m, w in enumerate(weights):
                    M[i * N + 3 * m : i * N + 3 * m + 3, j * N + 3 * m : j * N + 3 * m + 3] = w * A
            D_blocks.append(D)
        A_hat = (np.eye(n * N) - scipy.linalg.block_diag(*blocks) @ scipy.linalg.block_diag(*D_blocks)) @ M
        assert max(abs(np.linalg.eigvals(A_hat))) == pytest.approx(record["rho"], abs=1e-9)


@pytest.mark.parametrize("book", ["fast_gain_book", "ccl_gain_book"])
def test_a_book_designs_the_scenarios_that_are_others_renamed_once(book, request):
    records = {record["id"]: record for record in read_design(request.getfixturevalue(book))["scenarios"]}
    renamed = {
        id: (record["renamed_from"], {old: new for old, new in record["renaming"]})
        for id, record in records.items()
        if "renamed_from" in record
    }
    assert renamed == PAPER_RENAMED
    for id, (source, _) in renamed.items():
        assert records[id]["iterations"] == 0 and "renamed_from" not in records[source]
        for key in ("rho", "trace_P", "mse_ratio", "limit_ratio"):
            assert records[id][key] == records[source][key]


@pytest.mark.parametrize(("renamed", "source"), [("link-1-4", "link-1-2"), ("node-3", "node-1")])
def test_a_renamed_design_is_the_design_of_the_renamed_network(fast_config, renamed, source):
    q, r = fast_config.inputs.variance, fast_config.noise_variance
    scenarios = {s.id: s for s in failure_scenarios(fast_config.network)}
    nominal = design_scenario(fast_config, scenarios["nominal"])
    designed = design_scenario(fast_config, scenarios[source], nominal)
    done = renamed_design(designed, scenarios[renamed], PAPER_RENAMED[renamed][1])
    # Its error variances, computed afresh on the renamed network, are the source's permuted.
    network = scenarios[renamed].network
    variances = ErrorModel(MODEL, network, done.weights).steady_state_variances(done.gains, q, r)
    source_variances = ErrorModel(MODEL, designed.scenario.network, designed.weights).steady_state_variances(
        designed.gains, q, r
    )
    named_from = {new: old for old, new in PAPER_RENAMED[renamed][1].items()}
    slots = [designed.scenario.network.slot(named_from[vehicle]) for vehicle in network.vehicles]
    n = network.n
    expected = source_variances.reshape(n, n, 3)[np.ix_(slots, slots)].reshape(n, 3 * n)
    np.testing.assert_allclose(variances, expected, rtol=1e-9)
    # And designing the renamed network directly reaches the same optimum.
    direct = design_scenario(fast_config, scenarios[renamed], nominal).record
    assert done.record["objective"] == pytest.approx(direct["objective"], rel=1e-6)
    assert done.record["trace_P"] == pytest.approx(direct["trace_P"], rel=1e-6)
    assert done.record["rho"] == pytest.approx(direct["rho"], abs=1e-3)


@pytest.mark.parametrize("method", ["h2", "ccl"])
def test_a_design_told_not_to_use_symmetries_designs_every_target(method):
    config = parse_config(paper_data(design=FAST_DESIGN if method == "h2" else CCL_DESIGN), "paper.toml")
    scenario = next(s for s in failure_scenarios(config.network) if s.id == "link-1-3")  # a ring of four
    every = design_scenario(config, scenario, symmetric=False).record
    one = design_scenario(config, scenario).record
    assert one["iterations"] < every["iterations"]
    assert one["rho"] == pytest.approx(every["rho"], abs=1e-3)


def test_a_renaming_that_does_not_map_the_networks_is_refused(fast_config):
    scenarios = {s.id: s for s in failure_scenarios(fast_config.network)}
    designed = design_scenario(fast_config, scenarios["link-1-2"])
    with pytest.raises(ValueError, match="does not map link-1-2 onto link-2-1"):
        renamed_design(designed, scenarios["link-2-1"], {1: 1, 2: 4, 3: 3, 4: 2})


def test_a_vehicle_file_holds_only_its_own_blocks(fast_gain_book):
    payload = msgpack.unpackb(gain_file(fast_gain_book, 3).read_bytes())
    assert payload["vehicle"] == 3
    assert "node-3" not in payload["scenarios"]  # vehicle 3 is gone in that scenario
    nominal = payload["scenarios"]["nominal"]
    assert nominal["in_neighbors"] == [1, 2, 3, 4]
    # K_3 acts only on the positions of its in-neighbours.
    K = np.frombuffer(nominal["K"], dtype="<f8").reshape(12, 12)
    assert np.count_nonzero(K[:, [1, 2, 4, 5, 7, 8, 10, 11]]) == 0


def test_design_json_is_current_and_stale_books_are_detected(fast_config, fast_gain_book, tmp_path):
    assert is_current(fast_config, fast_gain_book)
    assert not is_current(fast_config, tmp_path)
    design = json.loads((fast_gain_book / "design.json").read_text())
    assert design["fingerprint"] == fast_config.design_fingerprint()
    # A book in an older format of the vehicle files (format 2 wrote no gains_format) is stale.
    old = tmp_path / "old"
    old.mkdir()
    for vehicle in fast_config.network.vehicles:
        gain_file(old, vehicle).write_bytes(gain_file(fast_gain_book, vehicle).read_bytes())
    del design["gains_format"]
    (old / "design.json").write_text(json.dumps(design))
    assert not is_current(fast_config, old)
    # Named by the user, it is not overwritten: refused before any vehicle tries to read it.
    with pytest.raises(GainBookError, match=r"gain files are platoon-gains/2, .* design it again"):
        ensure_gain_book(fast_config, old, workers=1, progress=None)
    # A design record of format 1 (the whole W[m][i][j]) is stale too, and refused when named; as a
    # run's record (a run directory's copy) its rho still reads.
    design.update(format="platoon-design/1", gains_format=GAINS_FORMAT)
    (old / "design.json").write_text(json.dumps(design))
    assert not is_current(fast_config, old)
    with pytest.raises(GainBookError, match=r"a platoon-design/1 record, .* design the book again"):
        ensure_gain_book(fast_config, old, workers=1, progress=None)
    assert design_rhos(old) == {record["id"]: record["rho"] for record in design["scenarios"]}
    (old / "design.json").write_text(json.dumps({"format": "platoon-design/1", "scenarios": [{"id": 1}]}))
    with pytest.raises(GainBookError, match="malformed scenarios"):
        design_rhos(old)


def test_corrupt_gain_files_are_refused(tmp_path):
    gain_file(tmp_path, 1).write_bytes(b"\xc1 not msgpack")
    with pytest.raises(GainBookError, match="unreadable gain file"):
        load_vehicle_gains(tmp_path, 1, MODEL)
    gain_file(tmp_path, 2).write_bytes(msgpack.packb({"format": GAINS_FORMAT, "vehicle": 1}))
    with pytest.raises(GainBookError, match="holds vehicle 1, not 2"):
        load_vehicle_gains(tmp_path, 2, MODEL)
    with pytest.raises(GainBookError, match="no gain file for vehicle 3"):
        load_vehicle_gains(tmp_path, 3, MODEL)
    gain_file(tmp_path, 4).write_bytes(msgpack.packb({"format": "platoon-gains/2", "vehicle": 4}))
    with pytest.raises(GainBookError, match="not a platoon-gains/4 file"):
        load_vehicle_gains(tmp_path, 4, MODEL)


@pytest.mark.parametrize(
    ("K", "problem"),
    [
        (np.eye(6).tolist(), "a bytes-like object is required"),  # format 2's lists of floats
        (np.eye(6).tobytes()[:-3], "buffer size must be a multiple of element size"),
        (np.eye(3).tobytes(), "K holds 9 numbers, not 6 x 6"),
    ],
    ids=["lists", "torn bytes", "wrong size"],
)
def test_a_malformed_gain_block_is_refused(K, problem, tmp_path):
    entry = {"vehicles": [1, 2], "in_neighbors": [1, 2], "weights": [0.5, 0.5], "K": K}
    payload = {"format": GAINS_FORMAT, "vehicle": 1, "scenarios": {"nominal": entry}}
    gain_file(tmp_path, 1).write_bytes(msgpack.packb(payload))
    with pytest.raises(GainBookError, match=f"scenario 'nominal' is malformed.*{problem}"):
        load_vehicle_gains(tmp_path, 1, MODEL)


def test_a_directed_path_has_fixed_modes_at_one():
    """The rank test passes for a directed path, yet vehicle 1 never hears anyone."""
    path = ErrorModel(MODEL, Network((1, 2, 3), ((1, 2), (2, 3))))
    modes = path.fixed_modes()
    assert modes.size > 0 and np.allclose(np.abs(modes), 1.0, atol=1e-6)
    with pytest.raises(FixedModeError, match="do not move under any block-diagonal gain"):
        path.require_no_fixed_modes()
    with pytest.raises(FixedModeError, match="do not move under any separable gain"):
        path.require_no_fixed_modes(separable=True)
    ring = ErrorModel(MODEL, Network((1, 2, 3), ((1, 2), (2, 3), (3, 1))))
    assert ring.fixed_modes().size == 0 and ring.fixed_modes(separable=True).size == 0


@st.composite
def strongly_connected_networks(draw):
    n = draw(st.integers(3, 5))
    order = draw(st.permutations(range(1, n + 1)))
    ring = {(order[i], order[(i + 1) % n]) for i in range(n)}  # a Hamiltonian cycle: strongly connected
    others = [(s, d) for s in range(1, n + 1) for d in range(1, n + 1) if s != d and (s, d) not in ring]
    extra = draw(st.lists(st.sampled_from(others), unique=True, max_size=3)) if others else []
    return Network(tuple(range(1, n + 1)), tuple(sorted(ring | set(extra))))


@pytest.mark.slow
@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(strongly_connected_networks())
def test_design_stabilises_random_strongly_connected_networks(network):
    error_model = ErrorModel(MODEL, network)
    assert error_model.fixed_modes().size == 0
    result = design_ccl(error_model, alpha=1.0, max_iterations=10)
    assert result.rho < 1.0 - RHO_TOLERANCE
    assert error_model.rho(error_model.full_gains(result.reduced_gains)) == pytest.approx(result.rho)
    assert error_model.fixed_modes(separable=True).size == 0
    h2 = design_h2(error_model, 0.1, 0.04)
    designed = ErrorModel(MODEL, network, h2.weights)
    assert h2.rho < 1.0 - RHO_TOLERANCE
    # The dense closed loop agrees with the per-target route the design took.
    dense = np.linalg.eigvals(designed.closed_loop(designed.full_gains(h2.reduced_gains)))
    assert max(abs(dense)) == pytest.approx(h2.rho, abs=1e-9)


@pytest.mark.parametrize("scenario", ["nominal", "link-2-3", "node-2"])
def test_per_target_ccl_meets_the_decay_rate_and_beats_the_full_blocks(scenario):
    """The separable per-target LMIs (the book's CCL) against the paper's full blocks, same settings."""
    network = next(s for s in failure_scenarios(NETWORK) if s.id == scenario).network
    error_model = ErrorModel(MODEL, network)
    full = design_ccl(error_model, alpha=0.9, max_iterations=30)
    per_target = design_ccl_per_target(error_model, alpha=0.9, max_iterations=30)
    assert per_target.rho < 0.9 - RHO_TOLERANCE
    # The rho it reports is the closed loop's, with the gains it returns.
    assert error_model.rho(error_model.full_gains(per_target.reduced_gains)) == pytest.approx(per_target.rho)
    assert error_model.target_gains(error_model.full_gains(per_target.reduced_gains)) is not None  # separable
    assert per_target.rho <= full.rho + 1e-4, (per_target.rho, full.rho)
    assert per_target.seconds < full.seconds


@pytest.mark.parametrize(("scenario", "designed"), [("nominal", 3), ("link-1-3", 1)])
def test_per_target_ccl_designs_a_target_a_symmetry_maps_onto_an_earlier_one_once(scenario, designed):
    # The paper's network is symmetric under swapping vehicles 2 and 4; without link 1 -> 3 it is a
    # ring of four, every target the first renamed.
    network = next(s for s in failure_scenarios(NETWORK) if s.id == scenario).network
    error_model = ErrorModel(MODEL, network)
    symmetries = automorphisms(network)
    renamed = design_ccl_per_target(error_model, alpha=1.0, max_iterations=10, symmetries=symmetries)
    direct = design_ccl_per_target(error_model, alpha=1.0, max_iterations=10)
    g = error_model.target_gains(error_model.full_gains(renamed.reduced_gains))
    firsts = first_targets(network, symmetries)
    assert sum(first == m for m, (first, _) in enumerate(firsts)) == designed
    for m, (first, pi) in enumerate(firsts):
        np.testing.assert_array_equal(g[m][pi], g[first])
    assert error_model.rho(error_model.full_gains(renamed.reduced_gains)) == pytest.approx(renamed.rho)
    assert renamed.rho == pytest.approx(direct.rho, abs=1e-6)
    assert renamed.iterations < direct.iterations


def test_a_design_that_finds_no_gain_is_one_line_not_a_traceback(tmp_path):
    # Averaged consensus over this 16-vehicle ring with chords (i -> i + 1, i + 2) gives no
    # stabilising start for h2.
    links = [list(link) for link in directed_circulant(16, (1, 2)).links]
    data = paper_data(
        name="k16",
        design={"method": "h2", "consensus": "average"},
        platoon={"vehicles": 16},
        network={"links": links},
    )
    config = write_toml(tmp_path / "k16.toml", data)
    command = [sys.executable, "-m", "platoon.cli", "design", str(config), "--out", str(tmp_path / "gains")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    (line,) = done.stderr.strip().splitlines()[-1:]
    assert re.fullmatch(
        r"platoon: design failed: scenario \S+: the start gains .* are not stabilising.*", line
    )
