"""A vehicle that lies or whose sensor fails: the faults, the tests' distributions, detection, isolation."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from platoon.core.config import ConfigError, load_config, parse_config
from platoon.core.estimation import ErrorModel
from platoon.core.gainbook import design_scenario
from platoon.core.graph import SWITCH_DELAY, failure_scenarios
from platoon.core.misbehaviour import Lie, SensorFault, SensorFaults
from platoon.core.monitor import EQUAL_VARIANCE, Alarm, Isolation, MonitorModel, VehicleMonitor
from platoon.core.monitor_design import monitor_models
from platoon.core.simulation import simulate_monitored
from tests.conftest import PAPER, REPO

FAULTY, START = 3, 200


def _config(false_alarm_rate: float = 1e-4, confirm: int = 2, **faults):
    data = load_config(PAPER).to_dict()
    data["design"].update(method="h2", consensus="per-target")
    data["faults"].update(faults)
    data["monitor"].update(false_alarm_rate=false_alarm_rate, confirm=confirm)
    return parse_config(data, "monitor")


@cache
def _designs():
    config = _config()
    kept = (s for s in failure_scenarios(config.network) if s.id == "nominal" or s.id.startswith("node-"))
    return {scenario.id: design_scenario(config, scenario) for scenario in kept}


# -- the faults ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fault", "expected"),
    [
        (SensorFault(2, "bias", 3, 1.5), [0, 0, 1.5, 1.5, 1.5]),
        (SensorFault(2, "drift", 3, 2.0, steps=2), [0, 0, 0.2, 0.4, 0]),  # T = 0.1: 2 m/s, 0.2 m a step
        (SensorFault(2, "spikes", 1, 5.0, probability=0.0), [0, 0, 0, 0, 0]),
    ],
)
def test_a_sensor_fault_moves_what_the_sensor_says(fault, expected):
    faults = SensorFaults([fault], (1, 2), T=0.1, noise_variance=0.04, seed=0)
    said = [faults.apply(k, np.array([10.0, 20.0]))[1] - 20.0 for k in range(1, 6)]
    np.testing.assert_allclose(said, expected, atol=1e-12)


def test_a_stuck_sensor_repeats_its_last_value_and_spikes_come_as_often_as_asked():
    stuck = SensorFaults([SensorFault(1, "stuck", 3, 0.0)], (1,), 0.1, 0.04, 0)
    said = [stuck.apply(k, np.array([float(k)]))[0] for k in range(1, 6)]
    assert said == [1.0, 2.0, 2.0, 2.0, 2.0]
    live = SensorFaults([], (1,), 0.1, 0.04, 0)  # one the operator plays as the run goes
    live.apply(1, np.array([1.0]))
    live.add(SensorFault(1, "stuck", 2, 0.0))
    assert [live.apply(k, np.array([float(k)]))[0] for k in range(2, 5)] == [2.0, 2.0, 2.0]
    spikes = SensorFaults([SensorFault(1, "spikes", 1, 5.0, probability=0.2)], (1,), 0.1, 0.04, 0)
    moved = np.array([spikes.apply(k, np.zeros(1))[0] for k in range(1, 5001)])
    assert set(np.unique(np.abs(moved))) == {0.0, 5.0}
    assert abs(np.mean(moved != 0) - 0.2) < 0.02


def test_a_noisier_sensor_has_its_variance_times_the_size():
    faults = SensorFaults([SensorFault(1, "noise", 1, 10.0)], (1,), 0.1, 0.04, 3)
    extra = np.array([faults.apply(k, np.zeros(1))[0] for k in range(1, 20001)])
    assert extra.var() == pytest.approx(9 * 0.04, rel=0.05)  # the sensor's own 0.04 comes on top


def test_a_liar_moves_what_it_tells_from_its_start():
    lie = Lie(3, "estimate", 5, offset=1.0, growth=2.0, of=2)
    xhat = np.arange(9.0)
    assert lie.told(4, 0.1, 7.0, xhat, (1, 2, 3))[1] is xhat
    y, told = lie.told(6, 0.1, 7.0, xhat, (1, 2, 3))
    assert (
        y == 7.0
        and told[3] == pytest.approx(3 + 1.2)
        and np.array_equal(np.delete(told, 3), np.delete(xhat, 3))
    )


@pytest.mark.parametrize(
    ("faults", "message"),
    [
        ({"sensor": [{"vehicle": 3, "kind": "melted", "from": 5}]}, "sensor fault kind must be one of"),
        ({"sensor": [{"vehicle": 9, "kind": "bias", "from": 5, "size": 1}]}, "out of range 1..4"),
        ({"sensor": [{"vehicle": 3, "kind": "noise", "from": 5, "size": 0.5}]}, "at least 1"),
        ({"lie": [{"vehicle": 3, "what": "everything", "from": 5}]}, "a lie is about one of"),
        ({"lie": [{"vehicle": 3, "what": "estimate", "when": 5}]}, "a lie is {vehicle"),
    ],
)
def test_a_fault_that_cannot_be_played_is_a_config_error(faults, message):
    with pytest.raises(ConfigError, match=message):
        _config(**faults)


# -- the tests, honest ------------------------------------------------------------------------


@pytest.mark.slow
def test_honest_runs_raise_alarms_at_most_at_the_configured_rate():
    rate = 1e-3  # high enough that its share of 10^5 vehicle-steps is measured, not just bounded
    config = _config(false_alarm_rate=rate, confirm=9)  # no isolation: every step is tested
    steps = 25_500  # 10^5 vehicle-steps of 4 vehicles past the design's transient
    run = simulate_monitored(config, _designs(), steps, seed=5)
    settle = 40
    alarmed = {(a.k, a.vehicle) for a in run.alarms}
    observed = len(alarmed) / (4 * (steps - settle))
    print(f"false alarms: {observed:.2e} of vehicle-steps at a configured rate of {rate:.0e}")
    assert observed <= rate
    assert observed > rate / 20  # the thresholds are the design's, not too wide to ever fire


def test_nothing_is_flagged_or_isolated_in_an_honest_run():
    run = simulate_monitored(_config(), _designs(), 3000, seed=2)
    assert run.alarms == [] and run.isolated == {}


@pytest.mark.slow
def test_honest_estimates_all_but_equal_by_design_on_sixteen_vehicles_raise_no_agreement_alarm():
    """On the 16-vehicle config's designed network some pairs of estimates are equal only to a
    variance of about 1e-13 m^2: their honest differences pass 1e-6 m, and must not be taken for lies."""
    data = load_config(REPO / "configs" / "platoon-16.toml").to_dict()
    data["monitor"].update(confirm=16)  # nobody isolated: every step tested
    config = parse_config(data, "sixteen")
    nominal = next(s for s in failure_scenarios(config.network) if s.id == "nominal")
    design = design_scenario(config, nominal)
    error_model = ErrorModel(config.model, design.scenario.network, design.weights)
    q, r, settings = config.inputs.variance, config.noise_variance, config.monitor
    models = monitor_models(error_model, design.gains, q, r, settings.window, settings.false_alarm_rate)
    D = np.concatenate([model.difference_var.ravel() for model in models.values()])
    assert np.any((D > 1e-14) & (D <= EQUAL_VARIANCE))  # the case this test is about
    run = simulate_monitored(config, {"nominal": design}, 1500, seed=3)
    assert [a for a in run.alarms if a.test == "agreement"] == []


# -- faults found, the right vehicle out ----------------------------------------------------------


def _found(run) -> float | None:
    """Seconds from the fault's start to the alarm that confirmed the faulty vehicle (None: never).

    Its isolation is in force ``SWITCH_DELAY`` steps later, once every vehicle has heard that alarm.
    """
    start = run.isolated.get(FAULTY)
    return None if start is None else (start - SWITCH_DELAY - START) * 0.1


@pytest.mark.parametrize(
    "faults",
    [
        {"sensor": [{"vehicle": FAULTY, "kind": "bias", "from": START, "size": 1.0}]},
        {"lie": [{"vehicle": FAULTY, "what": "estimate", "from": START, "offset": 5.0, "of": 1}]},
    ],
    ids=["bias 1 m", "lie 5 m"],
)
def test_a_one_metre_bias_or_a_five_metre_lie_is_found_within_a_second_and_only_its_vehicle_isolated(faults):
    for seed in range(10):
        run = simulate_monitored(_config(**faults), _designs(), START + 40, seed)
        assert set(run.isolated) == {FAULTY}, (seed, run.isolated)
        assert _found(run) <= 1.0 + 1e-9, (seed, _found(run))


def test_survivors_of_an_isolation_track_as_the_book_designed_them():
    faults = {"sensor": [{"vehicle": FAULTY, "kind": "stuck", "from": START}]}
    run = simulate_monitored(_config(**faults), _designs(), 3000, seed=1)
    assert set(run.isolated) == {FAULTY}
    after = run.isolated[FAULTY] + 50
    positions = [3 * (v - 1) for v in (1, 2, 3, 4) if v != FAULTY]  # of the survivors, in every estimate
    truth = run.result.truth[0, after:][:, positions]  # (steps, survivors)
    survivors = [v - 1 for v in (1, 2, 3, 4) if v != FAULTY]
    estimated = run.result.estimates[0, after:][:, survivors][:, :, positions]  # (steps, vehicle, target)
    squared = (estimated - truth[:, None, :]) ** 2
    central = ((run.result.kalman[0, after:][:, positions] - truth) ** 2).mean()
    predicted = _designs()[f"node-{FAULTY}"].record["mse_ratio"]["p"]
    assert squared.mean() / central == pytest.approx(predicted, rel=0.1)


def test_a_vehicle_that_lies_about_itself_from_the_start_cannot_be_told_and_is_not_flagged():
    # Where it says it is, measurement and estimate alike, or a sensor off by a metre all along.
    # Only it senses its own position: a constant lie from the first step is a vehicle elsewhere.
    for faults in (
        {"lie": [{"vehicle": FAULTY, "what": "position", "from": 1, "offset": 1.0}]},
        {"sensor": [{"vehicle": FAULTY, "kind": "bias", "from": 1, "size": 1.0}]},
    ):
        run = simulate_monitored(_config(**faults), _designs(), 2000, seed=4)
        assert run.alarms == [] and run.isolated == {}


# -- isolation ----------------------------------------------------------------------------------


def _alarm(k, vehicle, suspect, test="measurement", target=None):
    return Alarm(k, vehicle, suspect, test, suspect if target is None else target, 9.0, 4.0)


def test_a_suspect_is_out_once_enough_others_confirm_it_within_the_window():
    isolation = Isolation(confirm=2, window=10, delay=2)
    isolation.hear([_alarm(5, 2, 3), _alarm(20, 4, 3)])  # ten steps and more apart
    assert isolation.out_at(23) == frozenset()
    isolation.hear([_alarm(22, 2, 3), _alarm(22, 3, 3)])  # its own word about itself does not count
    assert isolation.out_at(23) == frozenset()  # step 22's alarms are weighed at 24
    assert isolation.out_at(24) == {3} and isolation.isolated == {3: 24}
    isolation.hear([_alarm(21, 1, 2), _alarm(21, 4, 2)])  # of a step weighed already: too late
    assert isolation.out_at(30) == {3}


def test_what_a_culprit_passed_on_is_not_its_neighbours_doing_whatever_order_the_alarms_come_in():
    lie = [_alarm(10, 2, 3, "agreement", 1), _alarm(10, 4, 3, "agreement", 1)]
    passed_on = [_alarm(11, 1, 2, "agreement", 1), _alarm(11, 5, 2, "agreement", 1)]
    for order in (lie + passed_on, passed_on + lie):
        isolation = Isolation(confirm=2, window=10, delay=2)
        for alarm in order:
            isolation.hear([alarm])
        assert isolation.out_at(20) == {3}, order


def test_an_estimate_alarm_alone_isolates_nobody():
    isolation = Isolation(confirm=2, window=10, delay=2)
    isolation.hear([_alarm(10, 2, 3, "estimate", 1), _alarm(10, 4, 3, "estimate", 1)])
    isolation.out_at(20)
    assert isolation.isolated == {}


def _one_sender_monitor(difference_var: list[float]) -> VehicleMonitor:
    """Vehicle 1 testing vehicle 2 about vehicles 1..n, with these variances of their position
    estimates' differences (the statistical tests' thresholds out of reach)."""
    n, window = len(difference_var), 3
    model = MonitorModel(
        vehicle=1,
        vehicles=tuple(range(1, n + 1)),
        senders=(2,),
        innovation_var=np.ones(1),
        signature=np.ones((1, window)),
        onset_scale=np.ones(1),
        difference_var=np.array([difference_var]),
        settle=0,
        z_threshold=np.inf,
        spread_threshold=np.full(1, np.inf),
        chi2_threshold=np.full(1, np.inf),
    )
    return VehicleMonitor(model)


@pytest.mark.parametrize(
    ("variance", "apart", "alarmed"),
    [
        (0.0, 0.5e-6, False),  # rounding
        (0.0, 2e-6, True),  # equal by design, and not: a lie
        (1e-13, 2e-6, False),  # all but equal: 6 of the design's standard deviations, within 10
        (1e-13, 1e-5, True),  # 30 of them
        (1e-13, 1.0, True),
    ],
)
def test_estimates_equal_by_design_must_agree_to_rounding_and_ten_of_their_standard_deviations(
    variance, apart, alarmed
):
    monitor = _one_sender_monitor([variance, 0.01])
    own = np.zeros(6)
    told = own.copy()
    told[0] = apart  # vehicle 2's position estimate of vehicle 1
    alarms = monitor.test(50, np.zeros(1), np.zeros(1), told[None, :], own)
    assert [(a.test, a.target) for a in alarms] == ([("agreement", 1)] if alarmed else [])


def test_no_agreement_is_asked_of_a_sender_off_the_design():
    monitor = _one_sender_monitor([0.0, 0.01])
    told = np.zeros((1, 6))
    told[0, 0] = 1.0
    assert monitor.test(50, np.zeros(1), np.zeros(1), told, np.zeros(6), exact=np.array([False])) == []
    assert [a.test for a in monitor.test(51, np.zeros(1), np.zeros(1), told, np.zeros(6))] == ["agreement"]
