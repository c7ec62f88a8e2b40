"""The co-simulation loop: plant, sensors, estimator FMUs and controller, stepped on one fixed clock.

Order of operations at IMU sample k (time t_k = k / imu_rate):

1. the plant integrates to t_k in whole physics steps, holding the surface commands set at the last
   controller tick (a zero-order hold: commands act from the physics step after the tick);
2. the sensors sample the truth at t_k (the magnetometer delivers a sample that is `latency` old);
3. on controller ticks (every imu_rate / controller_rate samples) the phase logic runs, then the
   controller reads the estimate for t_k (or the truth at t_k, when flying on truth) and sets the
   surface commands for the physics steps after t_k;
4. the estimator FMU the controller flies on has its estimate for t_k recorded and consumes the
   sample of t_k with doStep(t_k, h = 1 / imu_rate) (fastrot.estimator.EstimatorBank: the FMI
   calls made from C). As FMI defines it, its outputs then stand for t_k + h: they are the
   estimate that step 3 uses at the next sample;
5. the rest of the step is recorded (truth, sensor sample and controls at t_k), which completes
   row k, and telemetry is told of it;
6. the shadow estimators do what step 4 does, on the recorded sample of t_k, on a thread of their
   own a few rows behind (fastrot.estimator.BackgroundBank): nothing in the loop waits for them,
   telemetry waits before it reads their rows, and the run waits for them at its end. Each gets
   the same FMI calls in the same order as if it were stepped in step 4.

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
import math
import mmap
import time
from dataclasses import dataclass, field

import numpy as np

from fastrot.plant import TRUTH_LAYOUT, Plant, PlantStatus
from fastrot.scenario import Phase, Scenario, ScenarioError

SENSOR_LAYOUT = (("gyro", 0, (3,)), ("accel", 3, (3,)), ("mag", 6, (3,)), ("airspeed", 9, ()),
                 ("gps_velocity", 10, (3,)))
CONTROL_LAYOUT = (("aileron", 0, ()), ("elevator", 1, ()), ("rudder", 2, ()))
# The shadows' thread is handed recorded rows this many at a time (0.5 s at 200 Hz): each wake-up
# costs the loop about 25 us (measured in the flagship: the woken thread takes the loop's core for
# a moment), so 20 rows at a time cost 0.02 s of the flagship's 0.5 s. Telemetry waits for the
# rows it reads (every 5 s of a tlog; every 0.25 s of a live stream, which is paced anyway).
SHADOW_PUBLISH_ROWS = 100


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


def shared_zeros(shape, dtype=np.float64) -> np.ndarray:
    """A zeroed array in anonymous shared memory: a process forked after it is made sees every
    later write (telemetry's LogProcess reads the recorder's tables so). The pages come from the
    kernel already zeroed, and first touch costs less than NumPy's huge pages (0.02 against 0.14 s
    for the flagship's 55 MB, measured)."""
    dtype = np.dtype(dtype)
    size = int(np.prod(shape)) * dtype.itemsize
    return np.frombuffer(mmap.mmap(-1, max(size, 1)), dtype=dtype, count=int(np.prod(shape))).reshape(shape)


class Recorder:
    """Preallocated time series filled one row per step from flat source buffers.

    Each channel copies one whole buffer per step (one NumPy call), and is split into the named
    keys of docs/run-folder.md only when the series is exported. A channel made with `table` is
    filled by someone else (the estimator bank, from C); `record` counts its row too. The tables
    are in shared memory (shared_zeros).
    """

    def __init__(self, rows: int) -> None:
        self.rows = rows
        self.count = 0
        self._channels: list[tuple[str, tuple, np.ndarray]] = []
        self._copies: list[tuple[np.ndarray, np.ndarray]] = []  # (source, table) copied by record
        self.time = shared_zeros(rows)
        self.phase_index = shared_zeros(rows, dtype=np.int16)
        self.mag_count = shared_zeros(rows, dtype=np.int64)
        self.gps_count = shared_zeros(rows, dtype=np.int64)

    def add(self, prefix: str, layout: tuple, source: np.ndarray) -> np.ndarray:
        """A channel copied from `source` at each `record`; returns its table."""
        table = self.table(prefix, layout, source.size, source.dtype)
        self._copies.append((source, table))
        return table

    def table(self, prefix: str, layout: tuple, width: int, dtype=np.float64) -> np.ndarray:
        table = shared_zeros((self.rows, width), dtype=dtype)
        self._channels.append((prefix, layout, table))
        return table

    def record(self, time_s: float, phase_index: int, mag_count: int, gps_count: int) -> None:
        row = self.count
        self.time[row] = time_s
        self.phase_index[row] = phase_index
        self.mag_count[row] = mag_count
        self.gps_count[row] = gps_count
        for source, table in self._copies:
            table[row] = source
        self.count = row + 1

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

        return JSBSimGlider(physics_rate_hz=scenario.physics_rate_hz, **config)
    from fastrot.turntable import Turntable

    return Turntable(**config)


class _PhaseClock:
    """Which phase is flown, and when it ends (on its time limit or its `until` condition)."""

    def __init__(self, phases: list[Phase]) -> None:
        self.phases = phases
        self.index = 0
        self.start_s = 0.0
        self.start_times = [0.0]

    @property
    def phase(self) -> Phase:
        return self.phases[self.index]

    def advance(self, time_s: float, signals) -> bool:
        """Move on to the next phase when the current one is over; False when the last one is."""
        phase = self.phases[self.index]
        over = time_s >= self.start_s + phase.duration_s - 1e-9
        if not over and phase.until_signal is not None:
            value = signals(phase.until_signal)
            over = (phase.until_above is not None and value > phase.until_above) or (
                phase.until_below is not None and value < phase.until_below
            )
        if not over:
            return True
        if self.index + 1 == len(self.phases):
            return False
        self.index += 1
        self.start_s = time_s
        self.start_times.append(time_s)
        return True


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
    def estimator_named(name: str, parameters: dict) -> Estimator:
        return Estimator(parameters=parameters, fmu_path=scenario.estimator_fmu, instance_name=name)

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
    clock = _PhaseClock(scenario.phases)
    recoveries: list[list] = []  # [command time, recovered time, end time] per entry into "recover"
    previous_mode = None

    def signal(name: str) -> float:
        if name == "recovered":
            return 0.0 if controller.recovered_time is None else 1.0
        if name == "airspeed_mps":
            return truth.airspeed
        if name == "altitude_m":
            return truth.altitude
        if name == "height_agl_m":
            return truth.height_agl
        if name == "body_rate_dps":
            return math.degrees(math.sqrt(float(truth.body_rate @ truth.body_rate)))
        if name == "roll_deg":
            return math.degrees(math.atan2(truth.dcm[2, 1], truth.dcm[2, 2]))
        return math.degrees(-math.asin(max(-1.0, min(1.0, truth.dcm[2, 0]))))  # pitch_deg

    status, reason = Status.COMPLETED, "all phases flown"
    wall_start = time.perf_counter()
    k = 0
    try:
        recorder.add("truth_", TRUTH_LAYOUT, truth.values)
        recorder.add("control_", CONTROL_LAYOUT, controls)
        # the banks write each estimator's outputs for t_k into row k, from C, before it steps
        def tables(prefixes, instances):
            return [recorder.table(prefix, instance.output_layout, instance.outputs.size)
                    for prefix, instance in zip(prefixes, instances)]

        bank.record_into(tables(["est_"], [estimator]))
        if shadow_bank is not None:
            shadow_bank.record_into(tables([f"shadow__{name}__" for name in shadows], shadows.values()))
        for k in range(max_steps):
            t = k * imu_dt
            plant_status = plant.advance(t)
            if plant_status is not PlantStatus.RUNNING:
                status, reason = plant_status.value, f"plant stopped at t = {t:.3f} s: {plant_status.value}"
                break
            truth.time = t
            sample = sensors.sample(truth)
            if k == 0:
                samples = recorder.add("sensor_", SENSOR_LAYOUT, sample.values)
                # the flown estimator reads the sample straight from the sensor model's buffer,
                # the shadows its recorded copy
                sample_pointer = ctypes.c_void_p(sample.values.ctypes.data)
                if telemetry is not None:  # first: it may fork a log process, best done before any thread
                    telemetry.start(recorder.columns(), shadow_names,
                                    wait_for_rows=shadow_bank.wait if shadow_bank is not None else None)
                if shadow_bank is not None:
                    shadow_bank.start(samples, recorder.mag_count, recorder.gps_count, imu_dt)
            if k % controller_every == 0:
                if not clock.advance(t, signal):
                    break
                phase = clock.phase
                if phase.mode == "recover" and previous_mode != "recover":
                    recoveries.append([t, None, None])  # the controller starts a new recovery too
                elif phase.mode != "recover" and previous_mode == "recover":
                    recoveries[-1][2] = t
                previous_mode = phase.mode
                if fly_on == "truth":
                    commands = controller.update(t, phase.mode, truth.dcm, truth.body_rate, truth.airspeed, phase.stick)
                else:
                    commands = controller.update(t, phase.mode, estimator.dcm, sample.gyro, sample.airspeed, phase.stick)
                controls[:] = commands
                if recoveries and recoveries[-1][1] is None and controller.recovered_time is not None:
                    recoveries[-1][1] = controller.recovered_time
                plant.set_controls(controls[0], controls[1], controls[2])
            bank.step_buffer(sample_pointer, sample.mag_count, imu_dt, sample.gps_count, record_row=k)
            recorder.record(t, clock.index, sample.mag_count, sample.gps_count)
            if shadow_bank is not None and recorder.count % SHADOW_PUBLISH_ROWS == 0:
                shadow_bank.publish(recorder.count)
            if telemetry is not None:
                telemetry.update(t, k, clock.phase.name)
            if progress is not None and k % 2000 == 0:
                progress(k / max_steps)
    except KeyboardInterrupt as interrupt:  # Ctrl-C, or the CLI's SIGTERM handler
        status, reason = Status.INTERRUPTED, f"interrupted ({interrupt or 'Ctrl-C'}) at t = {k * imu_dt:.3f} s"
    except Exception as error:  # a run never loses its data: record why it ended instead
        status, reason = Status.ERROR, _error_reason(error, k * imu_dt)
    finally:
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

    series = recorder.series()
    series["phase_names"] = np.array([phase.name for phase in scenario.phases])
    series["phase_start_s"] = np.array(clock.start_times)
    series["shadow_names"] = np.array(shadow_names, dtype=str)
    return RunResult(
        status=status,
        reason=reason,
        sim_time_s=float(series["time"][-1]) if recorder.count else 0.0,
        wall_time_s=wall_time,
        steps=recorder.count,
        series=series,
        shadow_names=shadow_names,
        recoveries=[(command, recovered, k * imu_dt if end is None else end) for command, recovered, end in recoveries],
        true_gyro_scale=np.asarray(sensors.true_gyro_scale, dtype=float).copy(),
    )
