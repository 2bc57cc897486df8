import numpy as np
import pytest

from platoon.core.model import VehicleModel, selection_rows


def test_vehicle_matrices_are_the_papers():
    model = VehicleModel(T=0.1, tau=0.5)
    np.testing.assert_array_equal(model.A, [[1, 0.1, 0], [0, 1, 0.1], [0, 0, 0.8]])
    np.testing.assert_array_equal(model.B, [[0], [0], [2.0]])
    np.testing.assert_array_equal(model.C, [[1, 0, 0]])


def test_platoon_matrices_are_kronecker_products():
    model = VehicleModel(T=0.2, tau=0.4)
    A_g = model.A_g(3)
    assert A_g.shape == (9, 9)
    for i in range(3):
        np.testing.assert_array_equal(A_g[3 * i : 3 * i + 3, 3 * i : 3 * i + 3], model.A)
    assert np.count_nonzero(A_g) == 3 * np.count_nonzero(model.A)
    np.testing.assert_array_equal(model.C_g(3) @ np.arange(9.0), [0.0, 3.0, 6.0])


def test_process_covariance_only_drives_acceleration():
    Q = VehicleModel(T=0.1, tau=0.5).process_covariance(2, input_variance=0.1)
    expected = np.zeros((6, 6))
    expected[2, 2] = expected[5, 5] = 0.1 * 4.0
    np.testing.assert_allclose(Q, expected)


@pytest.mark.parametrize(("slots", "picked"), [((0,), [10.0]), ((2, 0), [16.0, 10.0])])
def test_selection_rows_pick_positions(slots, picked):
    x = np.arange(10.0, 19.0)
    np.testing.assert_array_equal(selection_rows(slots, 3) @ x, picked)
