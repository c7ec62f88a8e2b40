"""The FMU in an FMI importer other than fmpy: the Open Simulation Platform's libcosim (FMI 2.0,
through libcosimpy), driven with a constant sample, gives the outputs our fmpy driver gives.
(libcosim's own log lines on stderr include a spurious complaint about the `time` variable; see
measured.)"""

import numpy as np
import pytest

from fastrot import fmu
from fastrot.estimator import SAMPLE_INPUTS_WITHOUT_GPS, Estimator

libcosimpy = pytest.importorskip("libcosimpy", reason="libcosimpy ships wheels for x86_64 Linux only")
from fmpy import read_model_description  # noqa: E402
from libcosimpy.CosimExecution import CosimExecution  # noqa: E402
from libcosimpy.CosimObserver import CosimObserver  # noqa: E402
from libcosimpy.CosimSlave import CosimLocalSlave  # noqa: E402

# spinning at 1 rad/s about a slightly tilted axis, flying at 12 m/s: every extension is exercised
SAMPLE = {"gyro[1]": 0.02, "gyro[2]": -0.01, "gyro[3]": 1.0, "accel[1]": 0.3, "accel[2]": -0.2,
          "accel[3]": -9.7, "mag[1]": 20.0, "mag[2]": 3.0, "mag[3]": 40.0, "airspeed": 12.0}
OUTPUTS = [*(f"q[{i}]" for i in range(1, 5)), *(f"gyroGain[{i}]" for i in range(1, 4)),
           *(f"gyroDrift[{i}]" for i in range(1, 4)), "spinRate", "gainBoost"]


def test_libcosim_runs_the_fmu_to_the_same_outputs():
    path = str(fmu.build(2))
    references = {v.name: v.valueReference for v in read_model_description(path).modelVariables}
    steps, h = 400, 0.005
    execution = CosimExecution.from_step_size(step_size=int(round(h * 1e9)))  # nanoseconds
    index = execution.add_local_slave(CosimLocalSlave(fmu_path=path, instance_name="estimator"))
    for name, value in SAMPLE.items():
        assert execution.real_initial_value(index, references[name], value)
    assert execution.integer_initial_value(index, references["magCount"], 1)
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    assert execution.step(step_count=steps)
    through_libcosim = observer.last_real_values(index, [references[name] for name in OUTPUTS])

    row = np.array([SAMPLE[name] for name in SAMPLE_INPUTS_WITHOUT_GPS])  # no GPS
    with Estimator() as estimator:
        result = estimator.run(np.tile(row, (steps, 1)), np.ones(steps, dtype=np.int64), h)
    through_fmpy = [*result["q"][-1], *result["gyro_gain"][-1], *result["gyro_drift"][-1],
                    result["spin_rate"][-1], result["gain_boost"][-1]]
    assert abs(through_fmpy[0]) < 0.99  # the estimate really turned
    # libcosim keeps time in integer nanoseconds, so its h differs from 0.005 in the last bit
    np.testing.assert_allclose(through_libcosim, through_fmpy, rtol=1e-12, atol=1e-15)
