"""The FMU's bad-input rules, on both FMI versions: rejected samples warn and hold the estimate,
refused parameters name themselves and keep their old value, and illegal calls, unknown value
references and NULL arguments return an error status without crashing or breaking the instance."""

import ctypes
import math

import numpy as np
import pytest

from fastrot import fmu
from fastrot.estimator import ERROR, OK, WARNING, Estimator, EstimatorError, ParameterError
from test_fmu_streams import tumbling_stream

STREAM = tumbling_stream(count=300)
GOOD_ACCEL = [0.0, 0.0, -9.80665]
GOOD_MAG = [20.0, 0.0, 44.0]


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def estimator(request):
    with Estimator({"kiRollPitch": 0.05}, fmi_version=request.param) as instance:
        instance.run(STREAM.samples, STREAM.mag_count, STREAM.h)  # a state worth holding
        yield instance


def vr(estimator, *names):
    return (ctypes.c_uint * len(names))(*(estimator._variables[name].valueReference for name in names))


def call(estimator, function, vrs, values):
    """A raw Set*/Get* call with the version's argument list."""
    count = ctypes.c_size_t(len(vrs))
    extra = (count,) if estimator.fmi_version == 3 else ()
    return estimator._functions[function](estimator._component, vrs, count, values, *extra)


def get_real(estimator, name):
    values = (ctypes.c_double * 1)()
    assert call(estimator, "GetReal", vr(estimator, name), values) == OK
    return values[0]


def raw_step(estimator, h):
    function = estimator._functions["DoStep"]
    if estimator.fmi_version == 2:
        return function(estimator._component, ctypes.c_double(estimator.time), ctypes.c_double(h), ctypes.c_int(1))
    flags = [ctypes.c_bool() for _ in range(3)]
    last = ctypes.c_double()
    return function(estimator._component, ctypes.c_double(estimator.time), ctypes.c_double(h), ctypes.c_bool(True),
                    *(ctypes.byref(flag) for flag in flags), ctypes.byref(last))


@pytest.mark.parametrize("gyro, accel, mag, airspeed, reason", [
    ([math.nan, 0.0, 0.0], GOOD_ACCEL, GOOD_MAG, 0.0, "gyro"),
    ([0.0, math.inf, 0.0], GOOD_ACCEL, GOOD_MAG, 0.0, "gyro"),
    ([0.0, 0.0, 101.0], GOOD_ACCEL, GOOD_MAG, 0.0, "gyro"),
    ([0.0, 0.0, 1.0], [0.0, 0.0, -math.nan], GOOD_MAG, 0.0, "accel"),
    ([0.0, 0.0, 1.0], [0.0, 300.0, -400.0], GOOD_MAG, 0.0, "accel"),  # 51 g
    ([0.0, 0.0, 1.0], GOOD_ACCEL, [math.inf, 0.0, 0.0], 0.0, "mag"),
    ([0.0, 0.0, 1.0], GOOD_ACCEL, GOOD_MAG, math.nan, "airspeed"),
])
def test_rejected_sample_warns_counts_and_holds_the_estimate(estimator, gyro, accel, mag, airspeed, reason):
    before = estimator.outputs.copy()
    rejected = estimator.rejected_samples
    status = estimator.step(gyro, accel, mag, 999, airspeed, 0.005)
    assert status == WARNING
    assert "rejected" in estimator.messages[-1] and reason in estimator.messages[-1]
    assert estimator.rejected_samples == rejected + 1
    counter = estimator._scalar_index["rejected_samples"]
    assert np.array_equal(np.delete(estimator.outputs, counter), np.delete(before, counter))
    assert np.all(np.isfinite(estimator.outputs))
    # The next good sample is accepted again.
    assert estimator.step([0.0, 0.0, 0.1], GOOD_ACCEL, GOOD_MAG, 1000, 0.0, 0.005) == OK


def test_free_fall_and_missing_magnetometer_are_not_rejections(estimator):
    """Near-zero specific force skips the roll-pitch correction, a zero field the yaw one: both
    are valid samples, and the outputs stay finite."""
    for accel, mag in (([0.0, 0.0, 0.0], GOOD_MAG), (GOOD_ACCEL, [0.0, 0.0, 0.0]), ([0.0] * 3, [0.0] * 3)):
        for k in range(50):
            assert estimator.step([0.3, -0.2, 4.0], accel, mag, 2000 + k, 0.0, 0.005) == OK
        assert np.all(np.isfinite(estimator.outputs))
    assert estimator.rejected_samples == 0


@pytest.mark.parametrize("name, value", [
    ("kpRollPitch", math.nan), ("kpRollPitch", -0.1), ("kiYaw", math.inf), ("magLatency", 2.0),
    ("gyroGainLimit", 0.6), ("gainBoostStart", 0.0), ("magDeclination", 4.0), ("rotationUpdate", 3),
    ("rotationUpdate", -1),
])
def test_out_of_range_parameter_is_refused_by_name_and_keeps_its_value(estimator, name, value):
    variable = estimator._variables[name]
    old = (get_real(estimator, name) if variable.type in ("Real", "Float64")
           else estimator.slave.getInteger([variable.valueReference])[0] if estimator.fmi_version == 2
           else estimator.slave.getInt32([variable.valueReference])[0])
    with pytest.raises(ParameterError, match=name):
        estimator.set_parameters({name: value})
    assert name in estimator.messages[-1] and "refused" in estimator.messages[-1]
    if variable.type in ("Real", "Float64"):
        assert get_real(estimator, name) == old
    # The instance keeps working.
    assert estimator.step([0.0, 0.0, 0.1], GOOD_ACCEL, GOOD_MAG, 0, 0.0, 0.005) == OK


def test_parameter_errors_at_construction_name_the_parameter():
    with pytest.raises(ParameterError, match="unknown estimator parameter 'kpRoll'"):
        Estimator({"kpRoll": 0.1})
    with pytest.raises(ParameterError, match="dizzyProof"):
        Estimator({"dizzyProof": 2})
    with pytest.raises(ParameterError, match="kpYaw.*number"):
        Estimator({"kpYaw": "fast"})
    with pytest.raises(ParameterError, match="kpYaw"):
        Estimator({"kpYaw": 1e6})


@pytest.mark.parametrize("h", [0.0, -0.005, math.nan, math.inf, 2000.0])
def test_bad_step_size_is_an_error_and_changes_nothing(estimator, h):
    before = estimator.outputs.copy()
    time = get_real(estimator, "time")
    with pytest.raises(EstimatorError, match="step"):
        estimator.step([0.0, 0.0, 0.1], GOOD_ACCEL, GOOD_MAG, 0, 0.0, h)
    assert np.array_equal(estimator.outputs, before)
    assert get_real(estimator, "time") == time


def test_unknown_references_wrong_types_outputs_and_time_are_refused(estimator):
    values = (ctypes.c_double * 1)(1.0)
    for bad in (10_000, len(estimator._variables)):
        assert call(estimator, "GetReal", (ctypes.c_uint * 1)(bad), values) == ERROR
        assert f"unknown value reference {bad}" in estimator.messages[-1]
        assert call(estimator, "SetReal", (ctypes.c_uint * 1)(bad), values) == ERROR
    assert call(estimator, "SetReal", vr(estimator, "dizzyProof"), values) == ERROR
    assert "dizzyProof" in estimator.messages[-1] and "Boolean" in estimator.messages[-1]
    assert call(estimator, "SetReal", vr(estimator, "q[1]"), values) == ERROR
    assert "output" in estimator.messages[-1]
    assert call(estimator, "SetReal", vr(estimator, "time"), values) == ERROR
    assert call(estimator, "GetInteger", vr(estimator, "q[1]"), (ctypes.c_int32 * 1)()) == ERROR
    assert estimator.step([0.0, 0.0, 0.1], GOOD_ACCEL, GOOD_MAG, 0, 0.0, 0.005) == OK


def test_null_arguments_are_errors_not_crashes(estimator):
    functions, component = estimator._functions, estimator._component
    three = ctypes.c_size_t(3)
    extra = (three,) if estimator.fmi_version == 3 else ()
    assert functions["GetReal"](component, None, three, None, *extra) == ERROR
    assert functions["SetReal"](component, vr(estimator, "gyro[1]", "gyro[2]", "gyro[3]"), three, None, *extra) == ERROR
    assert "NULL" in estimator.messages[-1]
    assert functions["GetReal"](None, None, three, None, *extra) == ERROR
    if estimator.fmi_version == 3:
        function = functions["DoStep"]
        assert function(component, ctypes.c_double(0.0), ctypes.c_double(0.005), ctypes.c_bool(True),
                        None, None, None, None) == ERROR
        assert function(None, ctypes.c_double(0.0), ctypes.c_double(0.005), ctypes.c_bool(True),
                        None, None, None, None) == ERROR
    else:
        assert functions["DoStep"](None, ctypes.c_double(0.0), ctypes.c_double(0.005), ctypes.c_int(1)) == ERROR
    prefix = "fmi2" if estimator.fmi_version == 2 else "fmi3"
    dll = estimator.slave.dll
    state_size = "fmi2SerializedFMUstateSize" if estimator.fmi_version == 2 else "fmi3SerializedFMUStateSize"
    assert dll[state_size](component, None, None) == ERROR
    set_state = "fmi2SetFMUstate" if estimator.fmi_version == 2 else "fmi3SetFMUState"
    assert dll[set_state](component, None) == ERROR
    dll[f"{prefix}FreeInstance"](None)  # must simply return
    assert estimator.step([0.0, 0.0, 0.1], GOOD_ACCEL, GOOD_MAG, 0, 0.0, 0.005) == OK


def test_foreign_serialized_state_is_refused(estimator):
    deserialize = "fmi2DeSerializeFMUstate" if estimator.fmi_version == 2 else "fmi3DeserializeFMUState"
    good = estimator.get_state()
    for garbage in (b"\x00" * len(good), good[:-1], b"DCMSTATE" + good[8:16] + b"{not-our-token}" + good[31:]):
        buffer = ctypes.create_string_buffer(garbage, len(garbage))
        state = ctypes.c_void_p()
        assert estimator.slave.dll[deserialize](estimator._component, buffer, ctypes.c_size_t(len(garbage)),
                                                ctypes.byref(state)) == ERROR
        assert "not a state serialized by this DcmEstimator binary" in estimator.messages[-1]


def test_illegal_call_sequences_are_errors_and_the_instance_recovers(estimator):
    slave = estimator.slave
    dll, component, prefix = slave.dll, estimator._component, f"fmi{estimator.fmi_version}"
    assert dll[f"{prefix}ExitInitializationMode"](component) == ERROR  # already in step mode
    assert "step mode" in estimator.messages[-1]
    assert dll[f"{prefix}Terminate"](component) == OK
    assert raw_step(estimator, 0.005) == ERROR
    assert "terminated" in estimator.messages[-1]
    assert call(estimator, "SetReal", vr(estimator, "gyro[1]"), (ctypes.c_double * 1)(0.0)) == ERROR
    assert dll[f"{prefix}Reset"](component) == OK
    assert raw_step(estimator, 0.005) == ERROR  # instantiated: not initialised yet
    assert call(estimator, "GetReal", vr(estimator, "q[1]"), (ctypes.c_double * 1)()) == ERROR
    assert dll[f"{prefix}ExitInitializationMode"](component) == ERROR
    if estimator.fmi_version == 3:
        assert dll["fmi3EnterStepMode"](component) == ERROR  # no event mode in this FMU
    estimator.reset()  # the driver's reset: FMU reset plus initialisation
    assert estimator.step([0.0, 0.0, 0.1], GOOD_ACCEL, GOOD_MAG, 0, 0.0, 0.005) == OK


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_reset_returns_to_the_just_instantiated_state(fmi_version):
    """After a run with changed parameters and a rejected sample, fmiReset gives exactly what a
    fresh instance gives: default parameters, initial outputs, zero counters."""
    with Estimator(fmi_version=fmi_version) as fresh, Estimator(fmi_version=fmi_version) as used:
        used.set_parameters({"kpRollPitch": 0.9, "dizzyProof": False, "rotationUpdate": 0})
        used.run(STREAM.samples, STREAM.mag_count, STREAM.h)
        used.step([math.nan] * 3, GOOD_ACCEL, GOOD_MAG, 0, 0.0, 0.005)
        used.slave.reset()
        used._parameters = {}
        used._initialise()
        everything = [v.valueReference for v in used.model_description.modelVariables
                      if v.type in ("Real", "Float64")]
        get = (lambda e: e.slave.getReal(everything)) if fmi_version == 2 else (lambda e: e.slave.getFloat64(everything))
        assert get(used) == get(fresh)
        assert np.array_equal(used.outputs, fresh.outputs)
        assert used.run(STREAM.samples, STREAM.mag_count, STREAM.h)["q"].tolist() == \
            fresh.run(STREAM.samples, STREAM.mag_count, STREAM.h)["q"].tolist()


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_wrong_instantiation_token_is_refused(fmi_version, tmp_path):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    directory = extract(str(fmu.build(fmi_version)), unzipdir=str(tmp_path / "unzipped"))
    description = read_model_description(directory)
    slave_class = FMU2Slave if fmi_version == 2 else FMU3Slave
    slave = slave_class(guid="{00000000-0000-0000-0000-000000000000}", unzipDirectory=directory,
                        modelIdentifier=description.coSimulation.modelIdentifier)
    with pytest.raises(Exception, match="[Ii]nstantiate"):
        slave.instantiate()
    slave.freeLibrary()
