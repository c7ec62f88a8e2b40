"""A non-finite estimate never leaves the FMU: the step that produced it is an error saying why, the
instance refuses further steps and reads, and a reset brings it back (both FMI versions)."""

from __future__ import annotations

import numpy as np
import pytest

from fastrot.estimator import Estimator, EstimatorError

LEVEL = ([0.0, 0.0, 0.0], [0.0, 0.0, -9.80665], [20.0, 0.0, 40.0])


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_an_absurd_airspeed_fails_the_instance_instead_of_handing_out_nan(fmi_version):
    with Estimator(fmi_version=fmi_version) as estimator:
        gyro, accel, mag = LEVEL
        for k in range(20):
            estimator.step([0.0, 0.0, 3.0], accel, mag, 1, 30.0, 0.005)
        before = estimator.outputs.copy()
        with pytest.raises(EstimatorError, match="non-finite"):
            for k in range(50):  # finite, within no physical bound: 1e308 m/s turns the compensation into inf
                estimator.step([0.0, 0.0, 3.0], accel, mag, 1, 1e308, 0.005)
        assert np.all(np.isfinite(before))
        with pytest.raises(EstimatorError, match="failed"):
            estimator.step(gyro, accel, mag, 1, 30.0, 0.005)  # refused until reset
        estimator.reset()
        estimator.step(gyro, accel, mag, 1, 30.0, 0.005)
        assert np.all(np.isfinite(estimator.q)) and estimator.q[0] > 0.99
