"""The co-simulation loop: plant, sensors, estimator FMUs and controller, stepped on one fixed clock.

Order of operations at IMU sample k (time t_k = k / imu_rate):

1. the plant integrates to t_k in whole physics steps, holding the surface commands set at the last
   controller tick (a zero-order hold: commands act from the physics step after the tick);
2. the sensors sample the truth at t_k (the magnetometer delivers a sample that is `latency` old);
3. on controller ticks (every imu_rate / controller_rate samples) the phase clock checks whether
   the phase is over (on its time limit, or its condition on the truth sampled at t_k), then the
   controller reads the estimate for t_k (or the truth at t_k, when flying on truth) and sets the
   surface commands for the physics steps after t_k;
4. the estimator FMU the controller flies on has its estimate for t_k recorded and consumes the
   sample of t_k with doStep(t_k, h = 1 / imu_rate) (fastrot.estimator.EstimatorBank: the FMI
   calls made from C). As FMI defines it, its outputs then stand for t_k + h: they are the
   estimate that step 3 uses at the next sample;
5. the rest of the step is recorded (truth, sensor sample and controls at t_k), which completes
   row k; telemetry is told of the rows HAND_ON_ROWS at a time, and at each phase change;
6. the shadow estimators do what step 4 does, on the recorded sample of t_k, on a thread of their
   own a few rows behind (fastrot.estimator.BackgroundBank): nothing in the loop waits for them,
   telemetry waits before it reads their rows, and the run waits for them at its end. Each gets
   the same FMI calls in the same order as if it were stepped in step 4.

Steps 1-5 run in C (loop/cosim_loop.c, through `_Steps`), with the plant, sensor model, controller,
bank and recorder of the Python objects, for HAND_ON_ROWS rows at a time or up to the next
phase change; back in Python the rows are handed on and a phase change noted. A plant that Python
advances, or whose controls Python sets (the turntable; the glider where it cannot be stepped from
C), is advanced, and has its controls set, from Python at each step (each tick) in between.

So the estimate for t_k is built from the samples up to t_(k-1) (the gyro integrated over the
interval that ends at t_k), it is compared with the truth of the same instant, and the controller
acts on it at once; the plant sees each command one physics step after the sample it came from.
Row 0 holds the estimators' outputs before their first step (nothing has been measured yet), so
the metrics start at row 1. This is also what `fmpy simulate` does with sensors.csv: its result
row at t_k is the output after the doStep at t_(k-1).

A run always ends with its data: the loop stops on plant ground impact or divergence, an exception
or Ctrl-C, and `simulate` returns what was recorded with a status saying why it ended.
"""

from __future__ import annotations

import ctypes
import enum
import math
import time
from dataclasses import dataclass, field

import numpy as np

from fastrot.plant import TRUTH_LAYOUT, Plant, PlantStatus
from fastrot.scenario import CONDITION_SIGNALS, Phase, Scenario, ScenarioError
from fastrot.shared import shared_zeros

SENSOR_LAYOUT = (("gyro", 0, (3,)), ("accel", 3, (3,)), ("mag", 6, (3,)), ("airspeed", 9, ()),
                 ("gps_velocity", 10, (3,)))
CONTROL_LAYOUT = (("aileron", 0, ()), ("elevator", 1, ()), ("rudder", 2, ()))
GPS_POSITION_LAYOUT = (("gps_position", 0, (3,)),)  # the receiver's latitude, longitude (rad), altitude (m)
# The C loop returns to Python every this many recorded rows (0.5 s at 200 Hz), and at each phase
# change, to hand the rows on: to the shadows' thread, to telemetry and to the progress bar. Each
# wake-up of the shadows' thread costs the loop about 25 us (the woken thread takes the loop's core
# for a moment); in the flagship 152 of them cost 3 ms, and 400 or 1000 rows at a time made no
# difference within noise. Telemetry waits for the rows it reads (every 5 s of a tlog; every 0.25 s
# of a live stream, which is paced anyway and so is sent in bursts of 0.5 s of flight).
HAND_ON_ROWS = 100


class Status:
    """How a run ended (the `status` of metrics.json)."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    ERROR = "error"


@dataclass
class RunResult:
    status: str
    reason: str
    sim_time_s: float
    wall_time_s: float
    steps: int
    series: dict[str, np.ndarray]
    shadow_names: list[str]
    # (command time, recovered time or None, end time) of each recovery the scenario commanded, in
    # order; it ends when the scenario leaves "recover" (or the run ends)
    recoveries: list[tuple[float, float | None, float]]
    true_gyro_scale: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # how the plant was stepped: "C" (loop/jsbsim_plant.c on JSBSim's own objects) or "Python"
    plant_stepping: str = "Python"


class _LoopPhase(ctypes.Structure):
    """loop/cosim_loop.c's LoopPhase: a scenario phase as the C phase clock and ticks read it."""

    _fields_ = [("duration", ctypes.c_double), ("stick", ctypes.c_double * 3), ("untilAbove", ctypes.c_double),
                ("untilBelow", ctypes.c_double), ("mode", ctypes.c_int64), ("untilSignal", ctypes.c_int64)]


class _CosimLoop(ctypes.Structure):
    """loop/cosim_loop.c's CosimLoop, field by field (checked against its size when loaded)."""

    _fields_ = [(name, ctypes.c_void_p) for name in
                ("advance", "setControls", "plant", "truth", "sample", "sensors", "sampleValues", "magCount",
                 "gpsCount", "controllerUpdate", "controller", "recovered", "controllerDcm", "controllerRate",
                 "controllerAirspeed", "controls", "bankStep", "bank")] + [
        ("count", ctypes.c_size_t)] + [(name, ctypes.c_void_p) for name in
        ("components", "times", "haveCounts", "lastCounts", "outputs", "records", "statuses")] + [
        ("h", ctypes.c_double), ("counts", ctypes.c_int32 * 2), ("rows", ctypes.c_int64)] + [
        (name, ctypes.c_void_p) for name in
        ("timeColumn", "phaseColumn", "magColumn", "gpsColumn")] + [
        ("copyCount", ctypes.c_int64), ("copySources", ctypes.c_void_p * 4), ("copyTables", ctypes.c_void_p * 4),
        ("copyWidths", ctypes.c_int64 * 4), ("phases", ctypes.c_void_p), ("phaseCount", ctypes.c_int64),
        ("controllerEvery", ctypes.c_int64), ("phaseIndex", ctypes.c_int64), ("phaseStart", ctypes.c_double)] + [
        (name, ctypes.c_int64) for name in
        ("advancedStep", "sampledStep", "clockStep", "tickedStep", "recordedRows", "plantStatus", "sampleResult",
         "bankResult")]


# loop/cosim_loop.c's reasons for stopping
(_STOP_PLANT, _STOP_SENSORS, _STOP_BANK, _STOP_ROWS, _STOP_ADVANCE, _STOP_CONTROLS, _STOP_PHASE, _STOP_END,
 _STOP_CONTROLLER, _STOP_COMMANDS) = range(1, 11)
# loop/cosim_loop.c's condition signals, in its order
_LOOP_SIGNALS = ("airspeed_mps", "altitude_m", "height_agl_m", "body_rate_dps", "roll_deg", "pitch_deg", "recovered")
if set(_LOOP_SIGNALS) != set(CONDITION_SIGNALS):
    raise RuntimeError("fastrot.scenario.CONDITION_SIGNALS changed; update loop/cosim_loop.c and _LOOP_SIGNALS")


def _loop_function():
    from fastrot.fmu import loop_library

    library = loop_library()
    library.fastrot_loop_size.restype = ctypes.c_size_t
    if library.fastrot_loop_size() != ctypes.sizeof(_CosimLoop):
        raise RuntimeError("fastrot.cosim._CosimLoop no longer matches loop/cosim_loop.c's CosimLoop")
    library.fastrot_loop_run.restype = ctypes.c_int
    library.fastrot_loop_run.argtypes = (ctypes.c_void_p, ctypes.c_int64)
    return library.fastrot_loop_run


class _Event(enum.Enum):
    """Why `_Steps.run` returned."""

    ROWS = "the rows asked for are recorded"
    PHASE = "the next phase starts at the tick of `_Steps.sampled`"
    END = "the last phase is over at the tick of `_Steps.sampled` (not recorded)"
    PLANT = "the plant stopped (`_Steps.plant_status`)"


class _Steps:
    """The module docstring's steps 1-5, from C (loop/cosim_loop.c), on the run's plant, sensor
    model, controller, flown estimator's bank and recorder, over the scenario's phases: `run(rows)`
    samples, ticks and records steps until `rows` rows are recorded or an `_Event` needs the caller.
    Whatever else needs Python it does itself: advancing a plant that Python advances, setting its
    controls, refilling a noise block. `sampled` is the last step sampled, `recorded` the rows
    recorded, `phase_index` the phase flown; a sensor's, the controller's or the estimator's error is
    raised (`step` then says where)."""

    def __init__(self, plant: Plant, sensors, controller, controller_inputs: tuple, controls: np.ndarray, bank,
                 recorder: "Recorder", phases: list[Phase], controller_every: int, imu_dt: float,
                 sampled: int) -> None:
        from fastrot.controller import MODES

        self._run = _loop_function()
        loop = self._loop = _CosimLoop()
        self._plant, self._sensors, self._bank = plant, sensors, bank
        native = getattr(plant, "native_arguments", None)
        if native is not None:
            loop.advance, loop.setControls, loop.plant = native
        truth = plant.truth.values
        loop.truth = truth.ctypes.data
        loop.sample, loop.sensors, loop.sampleValues, loop.magCount, loop.gpsCount = sensors.sample_arguments
        loop.controllerUpdate, loop.controller, loop.recovered = controller.update_arguments
        # the dcm (3x3), body rate (3) and airspeed (1) the controller flies on, each contiguous
        self._inputs = controller_inputs  # kept alive with the pointers to them
        if any(not array.flags.c_contiguous for array in controller_inputs):
            raise ValueError("the controller's inputs must be contiguous views of the buffers the loop updates")
        loop.controllerDcm, loop.controllerRate, loop.controllerAirspeed = (
            array.ctypes.data for array in controller_inputs)
        self.controls = controls
        loop.controls = controls.ctypes.data
        (loop.bankStep, loop.bank, loop.count, loop.components, loop.times, loop.haveCounts, loop.lastCounts,
         loop.outputs, loop.records, loop.statuses) = bank.step_arguments
        loop.h = self.imu_dt = imu_dt
        loop.rows = recorder.rows
        loop.timeColumn, loop.phaseColumn, loop.magColumn, loop.gpsColumn = (
            column.ctypes.data for column in (recorder.time, recorder.phase_index, recorder.mag_count,
                                              recorder.gps_count))
        copies = recorder.copies
        if len(copies) > len(loop.copySources):
            raise ValueError(f"the loop copies at most {len(loop.copySources)} recorder channels, got {len(copies)}")
        self._copies = list(copies)  # kept alive with the pointers to them
        loop.copyCount = len(copies)
        for index, (source, table) in enumerate(copies):
            loop.copySources[index], loop.copyTables[index] = source.ctypes.data, table.ctypes.data
            loop.copyWidths[index] = source.size
        self._phases = (_LoopPhase * len(phases))(*(
            _LoopPhase(phase.duration_s, tuple(phase.stick),
                       math.nan if phase.until_above is None else phase.until_above,  # NaN: no condition
                       math.nan if phase.until_below is None else phase.until_below,
                       MODES.index(phase.mode),
                       -1 if phase.until_signal is None else _LOOP_SIGNALS.index(phase.until_signal))
            for phase in phases))
        loop.phases, loop.phaseCount = ctypes.addressof(self._phases), len(phases)
        if controller_every < 1:  # the C loop divides by it
            raise ValueError(f"the controller ticks every {controller_every} IMU steps; it must be at least 1")
        loop.controllerEvery = controller_every
        loop.phaseIndex, loop.phaseStart = 0, 0.0
        loop.advancedStep = loop.sampledStep = self.step = sampled  # the steps up to `sampled` are sampled already
        loop.clockStep = loop.tickedStep = -1
        self.plant_status: PlantStatus | None = None
        self._pointer = ctypes.addressof(loop)

    @property
    def sampled(self) -> int:
        return self._loop.sampledStep

    @property
    def recorded(self) -> int:
        return self._loop.recordedRows

    @property
    def phase_index(self) -> int:
        return self._loop.phaseIndex

    def run(self, rows: int) -> _Event:
        """Sample, tick and record steps until `rows` rows are recorded, or an event says why not."""
        loop = self._loop
        while True:
            stop = self._run(self._pointer, rows)
            self.step = loop.recordedRows  # the step it was at: sampled, ticked or recorded next
            if stop == 0:
                return _Event.ROWS
            if stop == _STOP_PHASE:
                return _Event.PHASE
            if stop == _STOP_END:
                return _Event.END
            if stop == _STOP_ADVANCE:
                status = self._plant.advance(self.step * self.imu_dt)
                if status is not PlantStatus.RUNNING:
                    self.plant_status = status
                    return _Event.PLANT
                loop.advancedStep = self.step
            elif stop == _STOP_PLANT:
                # the stopped plant's status, brought up to date
                self.plant_status = self._plant.advance(self.step * self.imu_dt)
                return _Event.PLANT
            elif stop == _STOP_CONTROLS:
                self._plant.set_controls(*self.controls.tolist())
            elif stop == _STOP_SENSORS:
                self._sensors.settle(loop.sampleResult, self.step * self.imu_dt)
            else:
                self._raise(stop)

    def _raise(self, stop: int) -> None:
        loop = self._loop
        if stop == _STOP_BANK:
            from fastrot.estimator import EstimatorError

            raise EstimatorError(self._bank.failure_message(loop.bankResult, self.imu_dt))
        if stop == _STOP_ROWS:
            raise IndexError(f"the loop: step {self.step} is beyond the recorder's {loop.rows} rows")
        if stop == _STOP_CONTROLLER:
            raise ValueError(f"the controller refused the tick at step {self.step}: its time went backwards")
        if stop == _STOP_COMMANDS:
            raise ValueError(f"the controller's commands are not finite: {self.controls.tolist()}")
        raise RuntimeError(f"the loop stopped for an unknown reason ({stop})")


class Recorder:
    """Preallocated time series filled one row per step from flat source buffers.

    The loop (`_Steps`, from C) fills row k: the time, phase index and sample counters, and a copy
    of each `add`ed channel's source; `count` says how many rows are filled. A channel made with
    `table` is filled by someone else (the estimator bank, from C). Channels are split into the
    named keys of docs/run-folder.md only when the series is exported. The tables are in shared
    memory (shared_zeros).
    """

    def __init__(self, rows: int) -> None:
        self.rows = rows
        self.count = 0
        self._channels: list[tuple[str, tuple, np.ndarray]] = []
        self.copies: list[tuple[np.ndarray, np.ndarray]] = []  # (source, table): row k copies source at step k
        self.time = shared_zeros(rows)
        self.phase_index = shared_zeros(rows, dtype=np.int16)
        self.mag_count = shared_zeros(rows, dtype=np.int64)
        self.gps_count = shared_zeros(rows, dtype=np.int64)

    def add(self, prefix: str, layout: tuple, source: np.ndarray) -> np.ndarray:
        """A channel copied from `source` at each step; returns its table."""
        table = self.table(prefix, layout, source.size, source.dtype)
        self.copies.append((source, table))
        return table

    def table(self, prefix: str, layout: tuple, width: int, dtype=np.float64) -> np.ndarray:
        table = shared_zeros((self.rows, width), dtype=dtype)
        self._channels.append((prefix, layout, table))
        return table

    def columns(self, rows: int | None = None) -> dict[str, np.ndarray]:
        """The named keys of docs/run-folder.md as views of the first `rows` rows (all of them by
        default: rows still to be recorded show up as they are)."""
        rows = self.rows if rows is None else rows
        out = {"time": self.time[:rows], "phase_index": self.phase_index[:rows],
               "sensor_mag_count": self.mag_count[:rows], "sensor_gps_count": self.gps_count[:rows]}
        for prefix, layout, table in self._channels:
            for name, start, shape in layout:
                size = int(np.prod(shape)) if shape else 1
                out[f"{prefix}{name}"] = table[:rows, start : start + size].reshape((rows, *shape))
        return out

    def series(self) -> dict[str, np.ndarray]:
        """The recorded rows by the named keys of docs/run-folder.md, as views of the tables
        (copying the flagship's 55 MB took about 40 ms of its run)."""
        return self.columns(self.count)


def build_plant(scenario: Scenario) -> Plant:
    """The plant the scenario names, configured from its plant table."""
    config = dict(scenario.plant_config)
    if scenario.plant == "glider":
        from fastrot.glider import JSBSimGlider

        # the scenario seed also seeds JSBSim's turbulence
        return JSBSimGlider(physics_rate_hz=scenario.physics_rate_hz, seed=scenario.seed, **config)
    from fastrot.turntable import Turntable

    return Turntable(**config)


def _view(values: np.ndarray, layout: tuple, name: str) -> np.ndarray:
    """The slice of the flat buffer `values` that `layout` (TRUTH_LAYOUT, SENSOR_LAYOUT) names."""
    for field_name, start, shape in layout:
        if field_name == name:
            return values[start:start + (int(np.prod(shape)) if shape else 1)]
    raise KeyError(name)


def _error_reason(error: Exception, time_s: float) -> str:
    return f"{type(error).__name__} at t = {time_s:.3f} s: {error}"


def simulate(
    scenario: Scenario,
    fly_on: str | None = None,
    with_shadows: bool = True,
    telemetry=None,
    progress=None,
) -> RunResult:
    """Fly `scenario` once; `fly_on` ("estimate" or "truth") overrides the scenario's choice.

    `telemetry` (a fastrot.telemetry.Telemetry) reads the recorded columns and is told of every
    step; `progress(fraction)` is called now and then. Exceptions and Ctrl-C end the run with what
    was recorded so far.
    """
    from fastrot.controller import Controller
    from fastrot.estimator import BackgroundBank, Estimator, EstimatorBank, EstimatorError
    from fastrot.fmu import build as build_fmu
    from fastrot.sensors import SensorModel

    fly_on = fly_on or scenario.fly_on
    imu_dt = 1.0 / scenario.imu_rate_hz
    controller_every = round(scenario.imu_rate_hz / scenario.controller_rate_hz)
    max_steps = int(math.floor(scenario.duration_s * scenario.imu_rate_hz + 1e-6)) + 1

    def build(section: str, factory):
        # The components validate their own tables; say which file and table was wrong.
        try:
            return factory()
        except (ValueError, TypeError) as error:
            raise ScenarioError(f"{scenario.path}: [{section}]: {error}") from None

    plant = build(scenario.plant, lambda: build_plant(scenario))
    truth = plant.truth
    sensors = build("sensors", lambda: SensorModel(scenario.sensors, seed=scenario.seed, imu_rate_hz=scenario.imu_rate_hz))
    controller = build("controller", lambda: Controller(scenario.controller))
    # one look-up of the (cached) FMU for all the instances: each costs a hash of the sources
    fmu_path = scenario.estimator_fmu or build_fmu(2)

    def estimator_named(name: str, parameters: dict) -> Estimator:
        return Estimator(parameters=parameters, fmu_path=fmu_path, instance_name=name)

    estimator = build("estimator", lambda: estimator_named("estimate", scenario.estimator))
    shadow_names = list(scenario.shadows) if with_shadows else []
    shadows = {
        name: build(f"shadows.{name}", lambda name=name: estimator_named(name, scenario.shadow_parameters(name)))
        for name in shadow_names
    }

    estimators = (estimator, *shadows.values())
    # One call from Python steps the estimator the controller flies on, with the same FMI calls it
    # would make on its own; the shadows step on a thread of their own, on the recorded samples.
    bank = EstimatorBank([estimator])
    shadow_bank = BackgroundBank(shadows.values()) if shadows else None
    recorder = Recorder(max_steps)
    controls = np.zeros(3)
    phase_index, phase_start_times = 0, [0.0]
    recoveries: list[list] = []  # [command time, recovered time, end time] per entry into "recover"
    previous_mode = None

    def phase_started(time_s: float) -> None:
        """A new recovery where the phase that starts enters "recover" (the controller starts one
        too), the end of one where it leaves it."""
        nonlocal previous_mode
        mode = scenario.phases[phase_index].mode
        if mode == "recover" and previous_mode != "recover":
            recoveries.append([time_s, None, None])
        elif mode != "recover" and previous_mode == "recover":
            recoveries[-1][2] = time_s
        previous_mode = mode

    status, reason = Status.COMPLETED, "all phases flown"
    wall_start = time.perf_counter()
    steps = None
    try:
        recorder.add("truth_", TRUTH_LAYOUT, truth.values)
        recorder.add("control_", CONTROL_LAYOUT, controls)
        plant_status = plant.advance(0.0)  # step 0 in Python: its sample lays out the sensors' table
        truth.time = 0.0
        sample = sensors.sample(truth)
        samples = recorder.add("sensor_", SENSOR_LAYOUT, sample.values)
        recorder.add("sensor_", GPS_POSITION_LAYOUT, sample.gps_position)
        # the banks write each estimator's outputs for t_k into row k, from C, before it steps
        def tables(prefixes, instances):
            return [recorder.table(prefix, instance.output_layout, instance.outputs.size)
                    for prefix, instance in zip(prefixes, instances)]

        bank.record_into(tables(["est_"], [estimator]))
        if shadow_bank is not None:
            shadow_bank.record_into(tables([f"shadow__{name}__" for name in shadows], shadows.values()))
        if telemetry is not None:  # first: it may fork a log process, best done before any thread
            telemetry.start(recorder.columns(), shadow_names,
                            wait_for_rows=shadow_bank.wait if shadow_bank is not None else None)
        if shadow_bank is not None:  # the flown estimator reads the sensor model's buffer, the shadows its records
            shadow_bank.start(samples, recorder.mag_count, recorder.gps_count, imu_dt)
        if fly_on == "truth":
            inputs = (truth.dcm, truth.body_rate, _view(truth.values, TRUTH_LAYOUT, "airspeed"))
        else:
            inputs = (estimator.dcm, sample.gyro, _view(sample.values, SENSOR_LAYOUT, "airspeed"))
        steps = _Steps(plant, sensors, controller, inputs, controls, bank, recorder, scenario.phases,
                       controller_every, imu_dt, sampled=0)
        published = told = 0
        phase_started(0.0)
        while plant_status is PlantStatus.RUNNING:
            # the flight, in C, up to the next phase change or HAND_ON_ROWS rows further on
            event = steps.run(min(steps.recorded + HAND_ON_ROWS, max_steps))
            recorder.count = steps.recorded
            if recoveries and recoveries[-1][1] is None and controller.recovered_time is not None:
                recoveries[-1][1] = controller.recovered_time
            if shadow_bank is not None and recorder.count - published >= HAND_ON_ROWS:
                published = recorder.count
                shadow_bank.publish(published)
            if telemetry is not None:
                telemetry.update_rows(told, recorder.count, imu_dt, scenario.phases[phase_index].name)
                told = recorder.count
            if progress is not None:
                progress(recorder.count / max_steps)
            if event is _Event.PHASE:
                phase_index = steps.phase_index
                phase_start_times.append(steps.step * imu_dt)
                phase_started(phase_start_times[-1])
            elif event is _Event.PLANT:
                plant_status = steps.plant_status
            elif event is _Event.END or recorder.count == max_steps:
                break
        if plant_status is not PlantStatus.RUNNING:
            t = steps.step * imu_dt
            status, reason = plant_status.value, f"plant stopped at t = {t:.3f} s: {plant_status.value}"
    except KeyboardInterrupt as interrupt:  # Ctrl-C, or the CLI's SIGTERM handler
        at = steps.step if steps is not None else 0
        status, reason = Status.INTERRUPTED, f"interrupted ({str(interrupt) or 'Ctrl-C'}) at t = {at * imu_dt:.3f} s"
    except Exception as error:  # a run never loses its data: record why it ended instead
        status, reason = Status.ERROR, _error_reason(error, (steps.step if steps is not None else 0) * imu_dt)
    finally:
        if steps is not None:
            recorder.count = steps.recorded  # rows the C side completed before an interruption
        if shadow_bank is not None:
            shadow_bank.stop(recorder.count)  # every recorded row gets its shadow estimates
        wall_time = time.perf_counter() - wall_start
        for each_bank in (bank, shadow_bank):
            if each_bank is not None:
                each_bank.close()
        for fmu in estimators:
            fmu.free()
    if shadow_bank is not None and shadow_bank.failure is not None:
        # a shadow refused a step: the run ends where it did, as if the loop had stopped there
        recorder.count = min(recorder.count, shadow_bank.failed_row)
        if status != Status.ERROR:
            status, reason = Status.ERROR, _error_reason(EstimatorError(shadow_bank.failure), shadow_bank.failed_row * imu_dt)

    # a recovery still flown when the run ended ends there (at the tick the phases ran out, or the
    # last row)
    end_s = min(steps.step if steps is not None else 0, max_steps - 1) * imu_dt
    series = recorder.series()
    series["phase_names"] = np.array([phase.name for phase in scenario.phases])
    series["phase_start_s"] = np.array(phase_start_times)
    series["shadow_names"] = np.array(shadow_names, dtype=str)
    return RunResult(
        status=status,
        reason=reason,
        sim_time_s=float(series["time"][-1]) if recorder.count else 0.0,
        wall_time_s=wall_time,
        steps=recorder.count,
        series=series,
        shadow_names=shadow_names,
        recoveries=[(command, recovered, end_s if end is None else end) for command, recovered, end in recoveries],
        true_gyro_scale=np.asarray(sensors.true_gyro_scale, dtype=float).copy(),
        plant_stepping="C" if getattr(plant, "native_arguments", None) is not None else "Python",
    )
