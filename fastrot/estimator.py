"""Drive the DcmEstimator FMU through fmpy, one IMU sample per step, without per-step allocation.

fmpy loads the FMU and runs its life cycle (instantiate, initialise, reset, free). The per-step
path then calls the binary's fmi2SetReal / DoStep / GetReal (or the fmi3 ones) directly with
ctypes arrays built once: fmpy's public per-call API costs about 3x more (measured).

After each `step`, the estimate is read from one flat float64 buffer `outputs`, laid out as
`output_layout` ((name, first index, shape) like fastrot.plant.TRUTH_LAYOUT); the attributes
`q`, `euler`, `dcm`, `gyro_gain`, `gyro_drift`, `feedback` are NumPy views into it and
`spin_rate`, `gain_boost`, `error_roll_pitch`, `error_yaw`, `integrators_frozen`, `calibrating`,
`rejected_samples` read it on access.
"""

from __future__ import annotations

import atexit
import collections
import ctypes
import functools
import numbers
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi1 import printLogMessage
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi3 import FMU3Slave

from fastrot import fmu as fmu_build

# Status codes shared by FMI 2 and FMI 3.
OK, WARNING, DISCARD, ERROR, FATAL = 0, 1, 2, 3, 4

# Input order of one sample row: the run() batch layout (N, 13).
SAMPLE_INPUTS = ("gyro[1]", "gyro[2]", "gyro[3]", "accel[1]", "accel[2]", "accel[3]",
                 "mag[1]", "mag[2]", "mag[3]", "airspeed", "gpsVelocity[1]", "gpsVelocity[2]", "gpsVelocity[3]")
# Samples without a GPS (no fix ever delivered) may leave its velocity columns out.
SAMPLE_INPUTS_WITHOUT_GPS = SAMPLE_INPUTS[:10]
# The sample counters: a magnetometer sample or GPS fix is new when its counter changes.
COUNTER_INPUTS = ("magCount", "gpsCount")


# What the co-simulation reads of any estimator FMU flown in DcmEstimator's place.
REQUIRED_OUTPUTS = (*(f"q[{i}]" for i in range(1, 5)), *(f"dcm[{i},{j}]" for i in range(1, 4) for j in range(1, 4)),
                    *(f"gyroGain[{i}]" for i in range(1, 4)))


def check_estimator_fmu(path: Path) -> None:
    """Refuse, with a ValueError naming what is wrong, a file that is not an FMI 2 co-simulation FMU
    with this platform's binary and DcmEstimator's inputs and outputs (SAMPLE_INPUTS without the
    GPS, magCount, REQUIRED_OUTPUTS). Checked once per file version."""
    stat = Path(path).stat()
    _check_estimator_fmu(str(Path(path).resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=32)
def _check_estimator_fmu(path: str, modified_ns: int, size: int) -> None:
    import zipfile

    from fmpy import platform, read_model_description, sharedLibraryExtension

    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
        description = read_model_description(path)
    except Exception as error:  # a damaged zip, no or a broken modelDescription.xml (fmpy raises plain Exceptions)
        raise ValueError(f"not an FMU ({type(error).__name__}: {error})") from None
    if not description.fmiVersion.startswith("2"):
        raise ValueError(f"an FMI {description.fmiVersion} FMU; an estimator_fmu must be FMI 2")
    if description.coSimulation is None:
        raise ValueError("no co-simulation interface (an estimator_fmu steps itself)")
    binary = f"binaries/{platform}/{description.coSimulation.modelIdentifier}{sharedLibraryExtension}"
    if binary not in names:
        raise ValueError(f"no binary for this platform ({binary})")
    causality = {variable.name: variable.causality for variable in description.modelVariables}
    for wanted_names, wanted in ((SAMPLE_INPUTS_WITHOUT_GPS + ("magCount",), "input"), (REQUIRED_OUTPUTS, "output")):
        for name in wanted_names:
            if causality.get(name) != wanted:
                found = f"it is {causality[name]!r} there" if name in causality else "it has none"
                raise ValueError(f"needs DcmEstimator's {wanted} {name!r}, and {found}")


class EstimatorError(RuntimeError):
    """The FMU refused a call; the message carries the FMU's own log line."""


class ParameterError(ValueError):
    """An unknown parameter, or a value the FMU refused; the message names the parameter."""


# fmpy's native proxy (it formats FMI 2's variadic messages) forwards to one Python logger per
# process, so every instance shares one logger that routes each message by the component
# environment the FMU hands back: an instance's id -> its message deque.
_FMI2_MESSAGE_SINKS: dict[int, collections.deque] = {}


def _route_fmi2_message(environment, instance_name, status, category, message):
    sink = _FMI2_MESSAGE_SINKS.get(environment)
    if sink is not None:
        sink.append(message.decode("utf-8", "replace"))
    else:  # an FMU that is not ours (fmpy's default callbacks share the proxy): print as fmpy does
        printLogMessage(environment, instance_name, status, category, message)


_FMI2_PYTHON_LOGGER = fmi2CallbackLoggerTYPE(_route_fmi2_message)  # kept alive: the proxy calls it


@functools.lru_cache(maxsize=None)
def _fmi2_logger():
    """The native proxy's entry point, to put into each instance's callbacks."""
    from fmpy.logging import addLoggerProxy

    holder = fmi2CallbackFunctions()
    holder.logger = _FMI2_PYTHON_LOGGER
    addLoggerProxy(ctypes.byref(holder))  # makes _FMI2_PYTHON_LOGGER the proxy's target ...
    return holder.logger  # ... and puts the proxy itself here


def _snake_case(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _unpacked(fmu_path: Path):
    """The FMU extracted and its description parsed, once per process and FMU version on disk
    (both cost milliseconds; 100 instances share them)."""
    status = fmu_path.stat()
    return _unpack(str(fmu_path), status.st_mtime_ns, status.st_size)


EXTRACTION_PREFIX = "fastrot-fmu-"
_OWNER_FILE = "owner.pid"  # the process an extraction folder belongs to


@functools.lru_cache(maxsize=None)
def _unpack(fmu_path: str, modified_ns: int, size: int):
    # modified_ns and size only key the cache: a rebuilt FMU at the same path is unpacked afresh.
    if not _unpack.cache_info().currsize:
        remove_stale_extractions()
    directory = tempfile.mkdtemp(prefix=EXTRACTION_PREFIX)
    Path(directory, _OWNER_FILE).write_text(f"{os.getpid()}\n")
    atexit.register(shutil.rmtree, directory, True)
    extract(fmu_path, unzipdir=directory)
    return directory, read_model_description(directory)


def remove_stale_extractions(folder: str | None = None) -> list[str]:
    """Remove the FMU extraction folders whose owner process is gone (a process killed outright never
    ran its clean-up); a folder whose owner lives, or that names none yet, is never touched."""
    removed = []
    for directory in Path(folder or tempfile.gettempdir()).glob(f"{EXTRACTION_PREFIX}*"):
        try:
            owner = int((directory / _OWNER_FILE).read_text())
        except (OSError, ValueError):
            continue  # being made right now, or not ours to judge
        try:
            os.kill(owner, 0)
            continue  # alive (or a process that took its number): keep
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # another user's live process
        shutil.rmtree(directory, ignore_errors=True)
        removed.append(str(directory))
    return removed


def _output_layout(description):
    """Group the outputs by their base name, in value-reference order: Reals first (one GetReal
    fills them), then Booleans and Integers. Returns (layout, real vrs, boolean vrs, integer vrs)."""
    groups: dict[str, list] = {}
    for variable in description.modelVariables:
        if variable.causality == "output":
            groups.setdefault(variable.name.split("[")[0], []).append(variable)
    layout, value_references = [], {"Real": [], "Float64": [], "Boolean": [], "Integer": [], "Int32": []}
    start = 0
    for type_names in (("Real", "Float64"), ("Boolean",), ("Integer", "Int32")):
        for base, members in groups.items():
            if members[0].type not in type_names:
                continue
            indices = [tuple(int(i) for i in v.name[len(base) + 1:-1].split(",")) for v in members
                       if "[" in v.name]
            shape = tuple(max(index[axis] for index in indices) for axis in range(len(indices[0]))) if indices else ()
            layout.append((_snake_case(base), start, shape))
            value_references[members[0].type].extend(v.valueReference for v in members)
            start += len(members)
    reals = value_references["Real"] + value_references["Float64"]
    integers = value_references["Integer"] + value_references["Int32"]
    return tuple(layout), reals, value_references["Boolean"], integers


class Estimator:
    """One DcmEstimator FMU instance. `parameters` maps FMI parameter names (camelCase, as in the
    model description) to values; anything not given keeps the FMU's default."""

    def __init__(self, parameters: dict | None = None, fmi_version: int = 2, fmu_path=None,
                 instance_name: str = "estimator"):
        self._freed = True  # nothing to free until the FMU is instantiated
        if fmi_version not in (2, 3):
            raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
        self.fmi_version = fmi_version
        fmu_path = Path(fmu_path) if fmu_path is not None else fmu_build.build(fmi_version)
        directory, self.model_description = _unpacked(fmu_path.resolve())
        if not self.model_description.fmiVersion.startswith(str(fmi_version)):
            raise ValueError(f"{fmu_path} is an FMI {self.model_description.fmiVersion} FMU, "
                             f"not FMI {fmi_version}")
        self._variables = {v.name: v for v in self.model_description.modelVariables}
        self._parameters = dict(parameters or {})
        for name in self._parameters:
            self._parameter(name)  # unknown names fail before anything is instantiated
        self.messages: collections.deque[str] = collections.deque(maxlen=100)

        slave_class = FMU2Slave if fmi_version == 2 else FMU3Slave
        self.slave = slave_class(guid=self.model_description.guid,
                                modelIdentifier=self.model_description.coSimulation.modelIdentifier,
                                unzipDirectory=directory, instanceName=instance_name)
        self._bind_functions()
        self._allocate_buffers()
        if fmi_version == 2:
            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.logger = _fmi2_logger()
            # The FMU hands this environment back with every message: it says whose message it is.
            self._log_key = id(self)
            self._callbacks.componentEnvironment = self._log_key
            _FMI2_MESSAGE_SINKS[self._log_key] = self.messages
            self.slave.instantiate(callbacks=self._callbacks)
        else:
            self.slave.instantiate(logMessage=self._log_fmi3)
        self._component = ctypes.c_void_p(self.slave.component)
        self._freed = False
        self._stepping_bank = None  # a BackgroundBank whose thread steps this instance, while it does
        self._advance, self._read_outputs = self._build_fast_path()
        try:
            self._initialise()
        except Exception:
            self.free()  # a refused parameter must not leak the instance
            raise

    # ---- logging ----

    def _log_fmi3(self, environment, status, category, message):
        self.messages.append(message.decode("utf-8", "replace"))

    def _failure(self, what: str) -> str:
        return f"{what}: {self.messages[-1]}" if self.messages else what

    # ---- set-up ----

    def _bind_functions(self):
        """The FMI functions the fast path calls, as fresh ctypes function objects (not fmpy's
        wrappers) without argument types: every argument is a ctypes object built once, which
        saves about half of each call's cost over converting Python numbers."""
        names = ("SetReal", "SetInteger", "SetBoolean", "GetReal", "GetInteger", "GetBoolean", "DoStep")
        fmi3_names = {"SetReal": "SetFloat64", "SetInteger": "SetInt32", "GetReal": "GetFloat64",
                      "GetInteger": "GetInt32"}
        self._functions = {}
        for name in names:
            exported = f"fmi2{name}" if self.fmi_version == 2 else f"fmi3{fmi3_names.get(name, name)}"
            function = self.slave.dll[exported]
            function.restype = ctypes.c_int
            self._functions[name] = function

    def _call_setter(self, name, vr_array, values):
        """A Set* call of the slow path; FMI 3 passes the value count as well."""
        count = ctypes.c_size_t(len(vr_array))
        arguments = (self._component, vr_array, count, values) + ((count,) if self.fmi_version == 3 else ())
        return self._functions[name](*arguments)

    def _vr_array(self, names):
        return (ctypes.c_uint * len(names))(*(self._variables[name].valueReference for name in names))

    def _allocate_buffers(self):
        layout, reals, booleans, integers = _output_layout(self.model_description)
        self.output_layout = layout
        self.outputs = np.zeros(len(reals) + len(booleans) + len(integers))
        self._real_count, self._boolean_count = len(reals), len(booleans)
        self._output_real_vrs = (ctypes.c_uint * len(reals))(*reals)
        self._output_boolean_vrs = (ctypes.c_uint * len(booleans))(*booleans)
        self._output_integer_vrs = (ctypes.c_uint * len(integers))(*integers)
        boolean_type = ctypes.c_int if self.fmi_version == 2 else ctypes.c_bool
        self._boolean_values = (boolean_type * len(booleans))()
        self._integer_values = (ctypes.c_int32 * len(integers))()

        self._input_vrs = self._vr_array(SAMPLE_INPUTS)
        self._inputs = np.zeros(len(SAMPLE_INPUTS))
        self._inputs_pointer = ctypes.c_void_p(self._inputs.ctypes.data)
        self._counter_vrs = self._vr_array(COUNTER_INPUTS)
        self._counter_values = (ctypes.c_int32 * len(COUNTER_INPUTS))()
        self._last_counts = None  # (magCount, gpsCount) last set, None: set them at the next step
        # FMI 3 DoStep's four output flags, allocated once.
        self._step_flags = [ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool()]
        self._last_successful_time = ctypes.c_double()

        for name, start, shape in layout:
            if shape:  # vectors and the DCM: views that follow every step
                size = int(np.prod(shape))
                setattr(self, name, self.outputs[start:start + size].reshape(shape))
        self._scalar_index = {name: start for name, start, shape in layout if not shape}

    def _parameter(self, name):
        variable = self._variables.get(name)
        if variable is None or variable.causality != "parameter":
            known = ", ".join(v.name for v in self.model_description.modelVariables if v.causality == "parameter")
            raise ParameterError(f"unknown estimator parameter {name!r} (known: {known})")
        return variable

    def _apply_parameters(self, parameters: dict):
        for name, value in parameters.items():
            variable = self._parameter(name)
            vr = (ctypes.c_uint * 1)(variable.valueReference)
            if variable.type in ("Real", "Float64"):
                if isinstance(value, bool) or not isinstance(value, numbers.Real):
                    raise ParameterError(f"estimator parameter {name!r} must be a number, got {value!r}")
                setter, values = "SetReal", (ctypes.c_double * 1)(value)
            elif variable.type == "Boolean":
                if isinstance(value, float) or value not in (True, False):
                    raise ParameterError(f"estimator parameter {name!r} must be true or false, got {value!r}")
                setter = "SetBoolean"
                values = ((ctypes.c_int if self.fmi_version == 2 else ctypes.c_bool) * 1)(bool(value))
            else:
                if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                    raise ParameterError(f"estimator parameter {name!r} must be an integer, got {value!r}")
                setter, values = "SetInteger", (ctypes.c_int32 * 1)(int(value))
            if self._call_setter(setter, vr, values) > WARNING:
                raise ParameterError(self._failure(f"estimator parameter {name!r} = {value!r} refused"))

    def _initialise(self):
        self._apply_parameters(self._parameters)
        if self.fmi_version == 2:
            self.slave.setupExperiment(startTime=0.0)
        self.slave.enterInitializationMode()
        self.slave.exitInitializationMode()
        self.time = 0.0
        self._last_counts = None
        self._read_outputs()

    def set_parameters(self, parameters: dict):
        """Change parameters between steps (they are tunable); they also survive `reset`."""
        self._apply_parameters(parameters)
        self._parameters.update(parameters)

    # ---- stepping ----

    def _build_fast_path(self):
        """Closures for one step and for reading the outputs, with every ctypes argument bound
        once: attribute look-ups and conversions are what a Python step loop pays for."""
        f = self._functions
        component, outputs = self._component, self.outputs
        set_real, set_integer, do_step = f["SetReal"], f["SetInteger"], f["DoStep"]
        get_real, get_boolean, get_integer = f["GetReal"], f["GetBoolean"], f["GetInteger"]
        input_vrs, n_inputs = self._input_vrs, ctypes.c_size_t(len(self._input_vrs))
        counter_vrs, counter_values = self._counter_vrs, self._counter_values
        n_counters = ctypes.c_size_t(len(COUNTER_INPUTS))
        real_vrs, n_reals = self._output_real_vrs, ctypes.c_size_t(len(self._output_real_vrs))
        outputs_pointer = ctypes.c_void_p(outputs.ctypes.data)
        boolean_vrs, n_booleans, booleans = (self._output_boolean_vrs, ctypes.c_size_t(len(self._boolean_values)),
                                             self._boolean_values)
        integer_vrs, n_integers, integers = (self._output_integer_vrs, ctypes.c_size_t(len(self._integer_values)),
                                             self._integer_values)
        flag_slots = [(self._real_count + i, booleans, i) for i in range(len(booleans))]
        flag_slots += [(self._real_count + len(booleans) + i, integers, i) for i in range(len(integers))]
        fmi2 = self.fmi_version == 2
        no_prior_state = ctypes.c_int(1) if fmi2 else ctypes.c_bool(True)
        step_flags = [ctypes.byref(flag) for flag in self._step_flags] + [ctypes.byref(self._last_successful_time)]
        step_size = {}

        def read_outputs():
            if fmi2:
                get_real(component, real_vrs, n_reals, outputs_pointer)
                get_boolean(component, boolean_vrs, n_booleans, booleans)
                get_integer(component, integer_vrs, n_integers, integers)
            else:
                get_real(component, real_vrs, n_reals, outputs_pointer, n_reals)
                get_boolean(component, boolean_vrs, n_booleans, booleans, n_booleans)
                get_integer(component, integer_vrs, n_integers, integers, n_integers)
            for index, source, position in flag_slots:
                outputs[index] = source[position]

        def advance(inputs_pointer, counts, h):
            if fmi2:
                set_real(component, input_vrs, n_inputs, inputs_pointer)
            else:
                set_real(component, input_vrs, n_inputs, inputs_pointer, n_inputs)
            if counts != self._last_counts:
                counter_values[0], counter_values[1] = counts
                if fmi2:
                    set_integer(component, counter_vrs, n_counters, counter_values)
                else:
                    set_integer(component, counter_vrs, n_counters, counter_values, n_counters)
                self._last_counts = counts
            h_argument = step_size.get(h)
            if h_argument is None:
                h_argument = step_size[h] = ctypes.c_double(h)
            if fmi2:
                status = do_step(component, ctypes.c_double(self.time), h_argument, no_prior_state)
            else:
                status = do_step(component, ctypes.c_double(self.time), h_argument, no_prior_state, *step_flags)
            if status > WARNING:
                raise EstimatorError(self._failure(
                    f"DcmEstimator step at t = {self.time:.6f} s with h = {h!r} failed (status {status})"))
            self.time += h
            read_outputs()
            return status

        return advance, read_outputs

    def step(self, gyro, accel, mag, mag_count, airspeed, h, gps_velocity=None, gps_count=0) -> int:
        """Consume one IMU sample (gyro rad/s, accel m/s^2, mag any unit, magnetometer sample
        counter, airspeed m/s; the GPS fix's velocity NED m/s, kept from the last call when None,
        and the fix counter, 0 without a GPS) and advance by h seconds. Returns the FMI status:
        0 OK, 1 a rejected sample (the estimate held; see `messages`). A refused step raises
        EstimatorError."""
        inputs = self._inputs
        inputs[0:3] = gyro
        inputs[3:6] = accel
        inputs[6:9] = mag
        inputs[9] = airspeed
        if gps_velocity is not None:
            inputs[10:13] = gps_velocity
        return self._advance(self._inputs_pointer, (int(mag_count), int(gps_count)), h)

    def step_buffer(self, values_pointer: ctypes.c_void_p, mag_count: int, h: float, gps_count: int = 0) -> int:
        """`step` for a caller that keeps the sample in one contiguous float64 buffer of the
        SAMPLE_INPUTS order (gyro, accel, mag, airspeed, gpsVelocity): pass
        ctypes.c_void_p(buffer.ctypes.data), made once. Saves the copies of `step`; the
        co-simulation loop steps every estimator with the sensor model's buffer this way."""
        return self._advance(values_pointer, (mag_count, gps_count), h)

    def run(self, samples, mag_count, h, gps_count=0) -> dict[str, np.ndarray]:
        """Feed N samples (rows gyro[3], accel[3], mag[3], airspeed, and gpsVelocity[3] unless
        there is no GPS) with their magnetometer counters (N,), GPS fix counters (N,) and step size
        h (a number or (N,)); returns every output per step (keys as `output_layout`, shapes
        (N, ...)) and the FMI `status` of each step."""
        samples = np.asarray(samples, dtype=np.float64)
        if samples.ndim == 2 and samples.shape[1] == len(SAMPLE_INPUTS_WITHOUT_GPS):
            samples = np.hstack((samples, np.zeros((samples.shape[0], 3))))
        samples = np.ascontiguousarray(samples)
        if samples.ndim != 2 or samples.shape[1] != len(SAMPLE_INPUTS):
            raise ValueError(f"samples must have shape (N, {len(SAMPLE_INPUTS)}) or "
                             f"(N, {len(SAMPLE_INPUTS_WITHOUT_GPS)}) without a GPS, got {samples.shape}")
        count = samples.shape[0]
        counters = {}
        for name, values in (("mag_count", mag_count), ("gps_count", gps_count)):
            values = np.broadcast_to(np.asarray(values), (count,))
            if not np.issubdtype(values.dtype, np.integer):
                raise ValueError(f"{name} must be integers, got {values.dtype}")
            counters[name] = values.tolist()
        steps = np.broadcast_to(np.asarray(h, dtype=np.float64), (count,))
        recorded = np.empty((count, self.outputs.size))
        status = np.empty(count, dtype=np.int8)
        base, stride = samples.ctypes.data, samples.strides[0]
        counts = list(zip(counters["mag_count"], counters["gps_count"]))
        step_sizes = steps.tolist()
        advance = self._advance
        for i in range(count):
            status[i] = advance(ctypes.c_void_p(base + i * stride), counts[i], step_sizes[i])
            recorded[i] = self.outputs
        result = {name: recorded[:, start:start + (int(np.prod(shape)) if shape else 1)].reshape((count, *shape))
                  for name, start, shape in self.output_layout}
        for name in ("integrators_frozen", "calibrating"):
            result[name] = result[name].astype(bool)
        result["rejected_samples"] = result["rejected_samples"].astype(np.int64)
        result["status"] = status
        return result

    # ---- life cycle ----

    def get_state(self) -> bytes:
        """The whole FMU state, serialized (restore it with set_state, also into another instance)."""
        fmi2 = self.fmi_version == 2
        state = self.slave.getFMUstate() if fmi2 else self.slave.getFMUState()
        try:
            return bytes(self.slave.serializeFMUstate(state) if fmi2 else self.slave.serializeFMUState(state))
        finally:
            self.slave.freeFMUstate(state) if fmi2 else self.slave.freeFMUState(state)

    def set_state(self, data: bytes) -> None:
        fmi2 = self.fmi_version == 2
        state = self.slave.deSerializeFMUstate(data) if fmi2 else self.slave.deserializeFMUState(data)
        try:
            self.slave.setFMUstate(state) if fmi2 else self.slave.setFMUState(state)
        finally:
            self.slave.freeFMUstate(state) if fmi2 else self.slave.freeFMUState(state)
        self.time = self.slave.getReal([self._variables["time"].valueReference])[0] if fmi2 else \
            self.slave.getFloat64([self._variables["time"].valueReference])[0]
        self._last_counts = None
        self._read_outputs()

    def reset(self) -> None:
        """Back to the state right after construction (the FMU's reset, then the same parameters)."""
        self.slave.reset()
        self._initialise()

    def free(self) -> None:
        if self._stepping_bank is not None:  # never free an instance under a running thread
            self._stepping_bank.stop(self._stepping_bank.stepped_rows)
        if not self._freed:
            self._freed = True
            # Raw call: terminating an instance that never got initialised is refused (status
            # ignored), and fmpy's wrapper would raise before the instance is freed.
            self.slave.dll[f"fmi{self.fmi_version}Terminate"](self._component)
            self.slave.freeInstance()
            if self.fmi_version == 2:
                _FMI2_MESSAGE_SINKS.pop(self._log_key, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.free()

    def __del__(self):
        try:
            self.free()
        except Exception:
            pass


def _scalar_output(name: str, kind: type) -> property:
    """A read-only attribute for the scalar output `name` of Estimator.outputs, as `kind`."""

    def read(self: Estimator):
        return kind(self.outputs[self._scalar_index[name]])

    return property(read, doc=f"the {name} output of the last step")


for _name, _kind in (("spin_rate", float), ("gain_boost", float), ("error_roll_pitch", float),
                     ("error_yaw", float), ("integrators_frozen", bool), ("calibrating", bool),
                     ("rejected_samples", int)):
    setattr(Estimator, _name, _scalar_output(_name, _kind))


class _Fmi2Bank(ctypes.Structure):
    """fmu_src/fmi2_bank.c's Fmi2Bank: the FMI functions and value references of one FMU binary."""

    _fields_ = [(name, ctypes.c_void_p) for name in
                ("setReal", "setInteger", "doStep", "getReal", "getBoolean", "getInteger")] + [
        ("inputs", ctypes.POINTER(ctypes.c_uint)), ("inputCount", ctypes.c_size_t),
        ("counters", ctypes.c_uint * len(COUNTER_INPUTS)),
        ("reals", ctypes.POINTER(ctypes.c_uint)), ("realCount", ctypes.c_size_t),
        ("booleans", ctypes.POINTER(ctypes.c_uint)), ("booleanCount", ctypes.c_size_t),
        ("integers", ctypes.POINTER(ctypes.c_uint)), ("integerCount", ctypes.c_size_t),
    ]


@functools.lru_cache(maxsize=1)
def _bank_library():
    library = ctypes.CDLL(str(fmu_build.build_bank()))
    library.fastrot_bank_step.restype = ctypes.c_int
    library.fastrot_worker_start.restype = ctypes.c_void_p
    library.fastrot_worker_publish.argtypes = (ctypes.c_void_p, ctypes.c_size_t)
    for name in ("fastrot_worker_publish", "fastrot_worker_wait", "fastrot_worker_stop"):
        getattr(library, name).restype = ctypes.c_int
    return library


class EstimatorBank:
    """Several FMI 2 `Estimator`s of one FMU binary, stepped on the same sample with one foreign
    call: fmu_src/fmi2_bank.c makes each instance's Set/DoStep/Get calls, in `step_buffer`'s order,
    from C. The co-simulation steps the estimator it flies on and its shadows this way.

    While the bank steps them, the estimators' own `time` and magnetometer counter are kept here;
    `close()` hands them back, so the estimators can go on stepping on their own afterwards.

    `record_into(tables)` has each step copy every estimator's outputs, as they stand before the
    step, into row `record_row` of its table (from C: the co-simulation's recorder).
    """

    def __init__(self, estimators) -> None:
        self.estimators = list(estimators)
        if not self.estimators:
            raise ValueError("EstimatorBank needs at least one estimator")
        first = self.estimators[0]

        def entry_point(estimator):
            return ctypes.cast(estimator._functions["DoStep"], ctypes.c_void_p).value

        for estimator in self.estimators:
            if estimator.fmi_version != 2:
                raise ValueError("EstimatorBank steps FMI 2 instances only")
            if entry_point(estimator) != entry_point(first):
                raise ValueError("EstimatorBank steps instances of one FMU binary only")
        functions = first._functions
        self._bank = _Fmi2Bank(
            *(ctypes.cast(functions[name], ctypes.c_void_p) for name in
              ("SetReal", "SetInteger", "DoStep", "GetReal", "GetBoolean", "GetInteger")),
            first._input_vrs, len(first._input_vrs), first._counter_vrs,
            first._output_real_vrs, first._real_count,
            first._output_boolean_vrs, first._boolean_count,
            first._output_integer_vrs, len(first._integer_values),
        )
        count = len(self.estimators)
        self._count = ctypes.c_size_t(count)
        self._components = (ctypes.c_void_p * count)(*(e._component.value for e in self.estimators))
        self._times = (ctypes.c_double * count)(*(e.time for e in self.estimators))
        self._have_counts = (ctypes.c_int * count)(*(e._last_counts is not None for e in self.estimators))
        self._last_counts = ((ctypes.c_int32 * len(COUNTER_INPUTS)) * count)(
            *((e._last_counts or (0,) * len(COUNTER_INPUTS)) for e in self.estimators))
        self._counts = (ctypes.c_int32 * len(COUNTER_INPUTS))()
        self._outputs = (ctypes.c_void_p * count)(*(e.outputs.ctypes.data for e in self.estimators))
        self._records = (ctypes.c_void_p * count)()  # NULL: not recorded
        self._record_rows = 0
        self._statuses = (ctypes.c_int * count)()
        self._step = _bank_library().fastrot_bank_step
        self._bank_pointer = ctypes.byref(self._bank)
        self._h = {}

    def record_into(self, tables) -> None:
        """One table per estimator, in order: C-contiguous float64, rows as wide as its outputs.
        The bank keeps them alive while it writes into them."""
        tables = list(tables)
        if len(tables) != len(self.estimators):
            raise ValueError(f"EstimatorBank.record_into: {len(tables)} tables for {len(self.estimators)} estimators")
        for table, estimator in zip(tables, self.estimators):
            if not (table.dtype == np.float64 and table.ndim == 2 and table.flags.c_contiguous
                    and table.shape[1] == estimator.outputs.size):
                raise ValueError(f"EstimatorBank.record_into: a table for {estimator.outputs.size} outputs must be a "
                                 f"C-contiguous float64 array of shape (rows, {estimator.outputs.size}), "
                                 f"got {table.dtype} {table.shape}")
        self._record_tables = tables
        for index, table in enumerate(tables):
            self._records[index] = table.ctypes.data
        self._record_rows = min(len(table) for table in tables)

    def step_buffer(self, values_pointer: ctypes.c_void_p, mag_count: int, h: float, gps_count: int = 0,
                    record_row: int = 0) -> None:
        """Every estimator's `step_buffer(values_pointer, mag_count, h, gps_count)`, in order, in one
        call, after recording their outputs into row `record_row` of the `record_into` tables. A
        refused step raises EstimatorError naming the instance; the ones after it stay unstepped."""
        h_argument = self._h.get(h)
        if h_argument is None:
            h_argument = self._h[h] = ctypes.c_double(h)
        if self._record_rows and not 0 <= record_row < self._record_rows:
            raise IndexError(f"EstimatorBank: record row {record_row} outside the tables' {self._record_rows} rows")
        counts = self._counts
        counts[0], counts[1] = mag_count, gps_count
        failed = self._step(self._bank_pointer, self._count, self._components, self._times,
                            self._have_counts, self._last_counts, self._outputs, self._records,
                            ctypes.c_size_t(record_row), values_pointer, counts, h_argument, self._statuses)
        if failed != -1:
            raise EstimatorError(self.failure_message(failed, h))

    @property
    def step_arguments(self) -> tuple:
        """For a caller that steps the bank from C (fastrot.cosim): the address of
        fastrot_bank_step and its arguments up to `records`, in its order; a failed step's index
        goes to `failure_message`."""
        if self._record_rows == 0:
            raise RuntimeError("EstimatorBank: record_into() first")
        return (ctypes.cast(self._step, ctypes.c_void_p).value, ctypes.addressof(self._bank), self._count.value,
                ctypes.addressof(self._components), ctypes.addressof(self._times), ctypes.addressof(self._have_counts),
                ctypes.addressof(self._last_counts), ctypes.addressof(self._outputs), ctypes.addressof(self._records),
                ctypes.addressof(self._statuses))

    def failure_message(self, failed: int, h: float) -> str:
        """What to say of a step that returned `failed` (an instance's index, or -2)."""
        if failed == -2:
            return "EstimatorBank: more Boolean or Integer outputs than fmi2_bank.c holds"
        return self._step_failure(failed, h)

    def _step_failure(self, index: int, h: float) -> str:
        """What to say of estimator `index`'s refused step (its own log line included)."""
        estimator = self.estimators[index]
        return estimator._failure(
            f"DcmEstimator {estimator.slave.instanceName!r} step at t = {self._times[index]:.6f} s "
            f"with h = {h!r} failed (status {self._statuses[index]})")

    def close(self) -> None:
        """Hand each estimator its time and sample counters back."""
        for index, estimator in enumerate(self.estimators):
            estimator.time = self._times[index]
            if self._have_counts[index]:
                estimator._last_counts = tuple(self._last_counts[index])


class BackgroundBank(EstimatorBank):
    """An EstimatorBank whose estimators step on a C thread of their own (fmu_src/fmi2_bank.c's
    BankWorker), behind the co-simulation: for the estimators nothing in the loop waits for, the
    shadows. The loop records each sample into a table and publishes rows as it goes; the worker
    steps every estimator on every published row, in order, writing each estimate into its
    `record_into` table as the synchronous bank does, so the tables come out the same.

        bank.record_into(tables); bank.start(samples, mag_counts, gps_counts, h)
        bank.publish(rows)   # rows below `rows` are recorded: step them when you can
        bank.wait(rows)      # until they are stepped (before their estimates are read)
        bank.stop(rows)      # step the rows below `rows` and end the thread; then close()

    A refused step stops the worker: `failure` says which instance, `failed_row` at which row (the
    rows below it are stepped by every estimator), and the next `publish` raises EstimatorError.
    """

    def __init__(self, estimators) -> None:
        super().__init__(estimators)
        self._worker = None
        self._arrays = ()  # what the worker reads, kept alive with it
        self._h_value = 0.0
        self.stepped_rows = 0
        self.failed_row: int | None = None
        self.failure: str | None = None

    def start(self, samples: np.ndarray, mag_counts: np.ndarray, gps_counts: np.ndarray, h: float) -> None:
        """Step on the rows of `samples` (C-contiguous float64, a sample a row in SAMPLE_INPUTS
        order) and of the counter columns (C-contiguous int64), one row per record-table row."""
        if self._worker is not None:
            raise RuntimeError("BackgroundBank: already started")
        if not (samples.dtype == np.float64 and samples.ndim == 2 and samples.shape[1] == len(SAMPLE_INPUTS)):
            raise ValueError(f"BackgroundBank.start: samples must be float64 rows of {len(SAMPLE_INPUTS)} inputs, "
                             f"got {samples.dtype} {samples.shape}")
        for name, array in (("samples", samples), ("mag_counts", mag_counts), ("gps_counts", gps_counts)):
            if not array.flags.c_contiguous or len(array) < self._record_rows or (
                    name != "samples" and array.dtype != np.int64):
                raise ValueError(f"BackgroundBank.start: {name} must be C-contiguous{'' if name == 'samples' else ' int64'} "
                                 f"with at least the record tables' {self._record_rows} rows")
        self._arrays = (samples, mag_counts, gps_counts)
        self._h_value = h
        worker = _bank_library().fastrot_worker_start(
            self._bank_pointer, self._count, self._components, self._times, self._have_counts,
            self._last_counts, self._outputs, self._records, self._statuses,
            ctypes.c_void_p(samples.ctypes.data), ctypes.c_size_t(samples.shape[1]),
            ctypes.c_void_p(mag_counts.ctypes.data), ctypes.c_void_p(gps_counts.ctypes.data), ctypes.c_double(h))
        if not worker:
            raise EstimatorError("BackgroundBank: could not start the worker thread")
        self._worker = ctypes.c_void_p(worker)
        for estimator in self.estimators:
            estimator._stepping_bank = self

    def publish(self, rows: int) -> None:
        if self._worker is not None and _bank_library().fastrot_worker_publish(self._worker, rows) >= 0:
            self.wait(rows)  # learn which instance and row
            raise EstimatorError(self.failure)

    def wait(self, rows: int) -> None:
        """Until the rows below `rows` are stepped (publishing them first), or the worker stopped."""
        if self._worker is not None:
            self._settle(_bank_library().fastrot_worker_wait, ctypes.c_size_t(rows))

    def stop(self, rows: int) -> None:
        """Step the rows below `rows`, then end the thread (the estimators are the caller's again);
        a refused step is left in `failure`. Does nothing once stopped."""
        if self._worker is None:
            return
        library = _bank_library()
        library.fastrot_worker_publish(self._worker, rows)
        self._settle(library.fastrot_worker_stop)
        self._worker = None
        for estimator in self.estimators:
            estimator._stepping_bank = None

    def _settle(self, function, *arguments) -> None:
        stepped, failed_row = ctypes.c_size_t(), ctypes.c_size_t()
        failed = function(self._worker, *arguments, ctypes.byref(stepped), ctypes.byref(failed_row))
        self.stepped_rows = stepped.value
        if failed >= 0 and self.failure is None:
            self.failed_row = failed_row.value
            self.failure = self._step_failure(failed, self._h_value)

    def step_buffer(self, *arguments, **keywords) -> None:
        if self._worker is not None:
            raise RuntimeError("BackgroundBank: its worker steps the estimators; publish rows instead")
        super().step_buffer(*arguments, **keywords)

    def close(self) -> None:
        self.stop(self.stepped_rows)
        super().close()
