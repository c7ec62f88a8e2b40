"""From the plant's truth to what the autopilot's chips report: gyro, accelerometer, magnetometer, airspeed, GPS.

Deterministic from a seed: the chip's fixed errors (drawn where the configuration leaves them out)
and every noise stream come from `numpy.random.Generator`s spawned from one `SeedSequence(seed)`,
so the same configuration and seed give bit-identical samples.

Measurement models (body = the board's FRD axes, conventions in docs/conventions.md):

    gyro   = q(sat(M_g ω + b_g − o_g + w_g(t) + n_g))
    accel  = q(sat(M_a f_imu + b_a − o_a + w_a(t) + n_a)),   f_imu = f + ω̇ × r + ω × (ω × r)
    mag    = q(sat(S Rᵀ(t − latency) m_ned + h + n_m))        delivered at mag_rate_hz, held between
    airspeed = V + n_V, or 0 below airspeed_threshold_mps
    gps    = v_ned(t − gps_latency) + n_v                     delivered at gps_rate_hz (0: no GPS), held
    gps position = p(t − gps_latency) + e,  e_k = φ e_(k-1) + √(1 − φ²) σ w_k   at each fix, held

M = I + diag(scale) + cross-axis terms; b the chip's offset at power up; o the offset the power-up
calibration subtracts; w a bias random walk since power up; n white noise of the configured
density, σ = density·√(imu_rate / 2) per sample (the chip's low-pass filter set near Nyquist;
its group delay is not modelled: readings are of the truth at the sample instant);
sat clips to ±range; q rounds to the nearest LSB (lsb 0: no quantisation); r the IMU's position
from the centre of gravity; S and h the soft- and hard-iron errors. A differential-pressure
airspeed sensor says nothing useful near zero speed (its pressure noise maps to large speed errors
there), so readings under a threshold are reported as 0: a board on a bench then gets no bogus
centripetal correction from noise.

**Power-up calibration** (MatrixPilot zeroes its offsets at power up, assuming the board level and
still). The gyro offset removes b_g (the earth's rate, 0.004 °/s, which a real zeroing would
also absorb, is neglected). The accelerometer offset makes the chip read exactly
(0, 0, −g) at the configured power-up attitude: o_a = M_a f_pu + b_a − (0, 0, −g), with
f_pu = Rᵀ_pu (0, 0, −g). A board tilted at power up therefore has accelerometers that call that
tilt "level" while the gyros see the true rotation: the seed's misalignment, the cause of "dizzy".

**Magnetometer latency** is exact: a sample delivered at (IMU-step) time t carries the field at
t − latency, with the attitude interpolated (on the rotation group) between the truth attitudes of
the steps either side. The first delivery is at the first sample; times before the first truth
take its attitude. `mag_count` counts deliveries. The GPS velocity is delayed the same way
(interpolated linearly), and `gps_count` counts its fixes (0 without a GPS). The position fix
(latitude, longitude, altitude: not an estimator input, reported in the telemetry) is the truth's,
equally delayed, plus an error in NED metres that wanders as a first-order Gauss-Markov process
(φ = exp(−fix period / gps_position_error_time_s), stationary from the first fix), turned into
angles on a sphere of the mean earth radius.

Default error figures (keys left out) come from the parts on MatrixPilot's boards:
- InvenSense MPU-6000/MPU-6050 Product Specification PS-MPU-6000A-00 rev. 3.4 (2013), tables 6.1
  and 6.2: gyro ±2000 °/s range at 16.4 LSB/(°/s), scale-factor tolerance ±3 %, cross-axis ±2 %,
  initial ZRO ±20 °/s, rate noise density 0.005 °/s/√Hz; accelerometer (±8 g range, 4096 LSB/g)
  initial calibration tolerance ±3 %, cross-axis ±2 %, zero-g offset ±50 mg (x, y) / ±80 mg (z),
  noise density 400 µg/√Hz. Tolerances are drawn uniformly within ± the datasheet limit.
- Honeywell HMC5883L datasheet (gain 1090 LSB/gauss at ±1.3 Ga): 0.92 mG = 0.092 µT per LSB,
  output clipped at 2047 counts (≈188 µT), noise floor 2 mG = 0.2 µT.
- MatrixPilot reads the magnetometer at 4 Hz with 0.085 s latency (the seed).
- u-blox NEO-M8 data sheet (UBX-15031086): velocity accuracy 0.05 m/s (horizontal); the vertical
  0.1 m/s and the 0.1 s latency are estimates. Horizontal position accuracy 2.5 m CEP: σ = 2.5 /
  1.1774 = 2.1 m per axis; the vertical 4.2 m (twice) and the 60 s correlation time are estimates
  (satellite-geometry and atmospheric errors change over minutes). No GPS unless gps_rate_hz is set (MatrixPilot's
  u-blox runs at 4 Hz).
Estimates, not datasheet figures (the datasheets give none): the bias random walks (a drift of
≈0.05 °/s and ≈2 mg over 10 minutes at constant temperature, small against the datasheet's
temperature ranges of ±20 °/s and ±35 mg), the airspeed noise and threshold. Installation errors (hard and
soft iron, IMU lever arm, power-up tilt) default to none: they belong to the scenario.
"""

from __future__ import annotations

import ctypes
import functools
import math

import numpy as np

from fastrot.plant import STANDARD_GRAVITY, TRUTH_LAYOUT, Truth

_DEG = math.pi / 180.0
_MILLI_G = 1e-3 * STANDARD_GRAVITY


class _Draw:
    """A default drawn uniformly within ±limit (per component) when the key is left out."""

    def __init__(self, *limit) -> None:
        self.limit = limit


# key: (shape, default, meaning). Shapes: () number, (3,) vector, (3, 3) matrix, bool.
# A _Draw default is drawn from the chip generator; units are in the key's name.
CONFIG_KEYS: dict[str, tuple] = {
    "gyro_scale_pct": ((3,), _Draw(3.0, 3.0, 3.0), "per-axis scale error s (reads (1+s)·rate), %"),
    "gyro_cross_axis_pct": ((3, 3), _Draw(2.0), "cross-axis terms of M_g (zero diagonal), %"),
    "gyro_bias_dps": ((3,), _Draw(20.0, 20.0, 20.0), "chip offset at power up (zero-rate output), °/s"),
    "gyro_power_up_calibration": (bool, True, "zero the gyro offset at power up"),
    "gyro_bias_walk_dps_per_sqrt_s": ((), 0.002, "bias random walk, °/s/√s (estimate)"),
    "gyro_noise_density_dps_per_sqrt_hz": ((), 0.005, "white rate noise density, °/s/√Hz"),
    "gyro_range_dps": ((), 2000.0, "saturation, °/s"),
    "gyro_lsb_dps": ((), 1.0 / 16.4, "quantisation step, °/s (0: none)"),
    "accel_scale_pct": ((3,), _Draw(3.0, 3.0, 3.0), "per-axis scale error, %"),
    "accel_cross_axis_pct": ((3, 3), _Draw(2.0), "cross-axis terms of M_a (zero diagonal), %"),
    "accel_bias_mps2": ((3,), _Draw(50 * _MILLI_G, 50 * _MILLI_G, 80 * _MILLI_G), "chip zero-g offset, m/s²"),
    "accel_power_up_calibration": (bool, True, "zero the accelerometer offsets at power up (board assumed level)"),
    "accel_bias_walk_mps2_per_sqrt_s": ((), 8e-4, "bias random walk, m/s²/√s (estimate)"),
    "accel_noise_density_mps2_per_sqrt_hz": ((), 400e-6 * STANDARD_GRAVITY, "white noise density, m/s²/√Hz"),
    "accel_range_mps2": ((), 8.0 * STANDARD_GRAVITY, "saturation, m/s²"),
    "accel_lsb_mps2": ((), STANDARD_GRAVITY / 4096.0, "quantisation step, m/s² (0: none)"),
    "imu_position_m": ((3,), (0.0, 0.0, 0.0), "IMU position from the centre of gravity, body axes, m"),
    "power_up_roll_deg": ((), 0.0, "board roll while the offsets were zeroed, °"),
    "power_up_pitch_deg": ((), 0.0, "board pitch while the offsets were zeroed, °"),
    "mag_declination_deg": ((), 0.0, "earth field declination, east positive, °"),
    "mag_inclination_deg": ((), 60.0, "earth field inclination (dip), down positive, °"),
    "mag_intensity_ut": ((), 50.0, "earth field intensity, µT"),
    "mag_hard_iron_ut": ((3,), (0.0, 0.0, 0.0), "hard-iron offset, body axes, µT"),
    "mag_soft_iron": ((3, 3), ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), "soft-iron matrix S"),
    "mag_noise_ut": ((), 0.2, "white noise per sample (standard deviation), µT"),
    "mag_range_ut": ((), 2047 * 0.092, "saturation, µT"),
    "mag_lsb_ut": ((), 0.092, "quantisation step, µT (0: none)"),
    "mag_rate_hz": ((), 4.0, "sample delivery rate, Hz"),
    "mag_latency_s": ((), 0.085, "age of a delivered sample, s"),
    "airspeed_noise_mps": ((), 0.3, "white noise per sample (standard deviation), m/s (estimate)"),
    "airspeed_threshold_mps": ((), 2.0, "readings below this are reported as 0, m/s (estimate)"),
    "gps_rate_hz": ((), 0.0, "GPS velocity fixes per second, Hz (0: no GPS)"),
    "gps_latency_s": ((), 0.1, "age of a delivered fix, s (estimate)"),
    "gps_velocity_noise_mps": ((3,), (0.05, 0.05, 0.1), "white noise per fix (standard deviation), NED, m/s"),
    "gps_position_error_m": ((3,), (2.1, 2.1, 4.2), "position error (standard deviation), NED, m"),
    "gps_position_error_time_s": ((), 60.0, "correlation time of the position error, s (estimate)"),
}

# Keys that must be strictly positive, and those that must not be negative.
_POSITIVE = ("gyro_range_dps", "accel_range_mps2", "mag_range_ut", "mag_rate_hz", "mag_intensity_ut",
             "gps_position_error_time_s")
_NON_NEGATIVE = (
    "gyro_bias_walk_dps_per_sqrt_s", "gyro_noise_density_dps_per_sqrt_hz", "gyro_lsb_dps",
    "accel_bias_walk_mps2_per_sqrt_s", "accel_noise_density_mps2_per_sqrt_hz", "accel_lsb_mps2",
    "mag_noise_ut", "mag_lsb_ut", "mag_latency_s", "airspeed_noise_mps", "airspeed_threshold_mps",
    "gps_rate_hz", "gps_latency_s",
)


def ideal_config() -> dict:
    """A configuration with every error term off: the sensors report the truth (ranges kept)."""
    zero3 = [0.0, 0.0, 0.0]
    zero33 = [zero3[:], zero3[:], zero3[:]]
    return {
        "gyro_scale_pct": zero3[:], "gyro_cross_axis_pct": [row[:] for row in zero33], "gyro_bias_dps": zero3[:],
        "gyro_bias_walk_dps_per_sqrt_s": 0.0, "gyro_noise_density_dps_per_sqrt_hz": 0.0, "gyro_lsb_dps": 0.0,
        "accel_scale_pct": zero3[:], "accel_cross_axis_pct": [row[:] for row in zero33], "accel_bias_mps2": zero3[:],
        "accel_bias_walk_mps2_per_sqrt_s": 0.0, "accel_noise_density_mps2_per_sqrt_hz": 0.0, "accel_lsb_mps2": 0.0,
        "mag_noise_ut": 0.0, "mag_lsb_ut": 0.0, "airspeed_noise_mps": 0.0, "airspeed_threshold_mps": 0.0,
        "gps_velocity_noise_mps": zero3[:], "gps_position_error_m": zero3[:],
    }


def _validated(key: str, value, shape):
    """The value of `key` as float / tuple / nested tuple / bool, or a ValueError naming the key."""
    if shape is bool:
        if not isinstance(value, bool):
            raise ValueError(f"sensors.{key}: expected true or false, got {value!r}")
        return value
    def flat(item):
        return [leaf for part in item for leaf in flat(part)] if isinstance(item, (list, tuple)) else [item]

    if any(isinstance(leaf, bool) for leaf in flat(value)):  # TOML's true is no number, though NumPy takes it as 1
        raise ValueError(f"sensors.{key}: expected numbers, got true or false in {value!r}")
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"sensors.{key}: expected numbers of shape {shape or 'scalar'}, got {value!r}") from None
    if isinstance(value, bool) or array.shape != shape:
        raise ValueError(f"sensors.{key}: expected shape {shape or 'scalar'}, got {value!r}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"sensors.{key}: values must be finite, got {value!r}")
    return float(array) if shape == () else array.tolist()


def resolve_config(config: dict | None, chip_generator: np.random.Generator) -> dict:
    """Every key of CONFIG_KEYS with its value: given, default, or drawn (in CONFIG_KEYS order)."""
    config = dict(config or {})
    for key in config:
        if key not in CONFIG_KEYS:
            raise ValueError(f"sensors: unknown key {key!r} (known keys: {', '.join(CONFIG_KEYS)})")
    resolved = {}
    for key, (shape, default, _) in CONFIG_KEYS.items():
        # Draw every default even when it is given, so a key set in one scenario does not change
        # the draws of the others.
        if isinstance(default, _Draw):
            drawn = _draw(chip_generator, shape, default.limit)
        if key in config:
            resolved[key] = _validated(key, config[key], shape)
        elif isinstance(default, _Draw):
            resolved[key] = drawn
        else:
            resolved[key] = _validated(key, default, shape)
    for key in _POSITIVE:
        if resolved[key] <= 0.0:
            raise ValueError(f"sensors.{key}: must be > 0, got {resolved[key]}")
    for key in _NON_NEGATIVE:
        if resolved[key] < 0.0:
            raise ValueError(f"sensors.{key}: must be >= 0, got {resolved[key]}")
    for key in ("gps_velocity_noise_mps", "gps_position_error_m"):
        if min(resolved[key]) < 0.0:
            raise ValueError(f"sensors.{key}: must be >= 0, got {resolved[key]}")
    for key in ("gyro_cross_axis_pct", "accel_cross_axis_pct"):
        if any(resolved[key][i][i] != 0.0 for i in range(3)):
            raise ValueError(f"sensors.{key}: the diagonal must be zero (per-axis scale goes in the *_scale_pct key)")
    return resolved


def _draw(generator: np.random.Generator, shape, limit) -> list:
    if shape == (3, 3):
        matrix = generator.uniform(-limit[0], limit[0], size=(3, 3))
        np.fill_diagonal(matrix, 0.0)
        return matrix.tolist()
    return (generator.uniform(-1.0, 1.0, size=3) * np.asarray(limit)).tolist()


class _Triaxial(ctypes.Structure):
    """M x + bias + noise, saturated and quantised (sensors/sensor_model.c evaluates it)."""

    _fields_ = [("matrix", ctypes.c_double * 9), ("bias", ctypes.c_double * 3), ("range", ctypes.c_double),
                ("lsb", ctypes.c_double)]

    @classmethod
    def of(cls, matrix, bias, value_range: float, lsb: float) -> "_Triaxial":
        return cls((ctypes.c_double * 9)(*(float(v) for row in matrix for v in row)),
                   (ctypes.c_double * 3)(*(float(v) for v in bias)), value_range, lsb)


class _Schedule(ctypes.Structure):
    """Deliveries every `period` from the first sample on (schedule_due in sensor_model.c)."""

    _fields_ = [("period", ctypes.c_double), ("firstTime", ctypes.c_double), ("started", ctypes.c_int64),
                ("nextIndex", ctypes.c_int64)]


class _NoiseBlock(ctypes.Structure):
    _fields_ = [("rows", ctypes.POINTER(ctypes.c_double)), ("count", ctypes.c_int64), ("next", ctypes.c_int64)]


# The truth the C model reads (sensor_model.c's truth* fields: where each sits in Truth.values).
_TRUTH_FIELDS = {"Dcm": "dcm", "Rate": "body_rate", "AngularAccel": "body_angular_accel", "Force": "specific_force",
                 "Airspeed": "airspeed", "Velocity": "velocity_ned", "Latitude": "latitude",
                 "Longitude": "longitude", "Altitude": "altitude"}


class _SensorState(ctypes.Structure):
    """sensor_model.c's SensorModel, field by field (checked against its size when loaded)."""

    _fields_ = [
        ("gyro", _Triaxial), ("accel", _Triaxial), ("mag", _Triaxial),
        ("imuPosition", ctypes.c_double * 3), ("hasLeverArm", ctypes.c_int64),
        ("airspeedThreshold", ctypes.c_double), ("magLatency", ctypes.c_double),
        ("earthField", ctypes.c_double * 3), ("gpsLatency", ctypes.c_double), ("hasGps", ctypes.c_int64),
        ("gpsPositionSigma", ctypes.c_double * 3), ("gpsPositionDecay", ctypes.c_double),
        ("magSchedule", _Schedule), ("gpsSchedule", _Schedule),
        *((f"truth{name}", ctypes.c_int64) for name in _TRUTH_FIELDS),
        ("imuNoise", _NoiseBlock), ("magNoise", _NoiseBlock), ("gpsNoise", _NoiseBlock),
        ("gpsPositionNoise", _NoiseBlock),
        ("historyTime", ctypes.POINTER(ctypes.c_double)), ("historyDcm", ctypes.POINTER(ctypes.c_double)),
        ("historyVelocity", ctypes.POINTER(ctypes.c_double)), ("historyPosition", ctypes.POINTER(ctypes.c_double)),
        ("historySize", ctypes.c_int64), ("historyHead", ctypes.c_int64), ("historyCount", ctypes.c_int64),
        ("lastTime", ctypes.c_double), ("magCount", ctypes.c_int64), ("gpsCount", ctypes.c_int64),
        ("gpsPositionError", ctypes.c_double * 3), ("gpsPosition", ctypes.c_double * 3),
    ]


# fastrot_sensor_sample's results (sensor_model.c)
_NEED_IMU_NOISE, _NEED_MAG_NOISE, _NEED_GPS_NOISE, _NEED_GPS_POSITION_NOISE = 1, 2, 4, 8
_ERROR_TIME_ORDER, _ERROR_HISTORY_SHORT, _ERROR_NO_NOISE = -1, -2, -3
_DOUBLE_POINTER = ctypes.POINTER(ctypes.c_double)


@functools.cache
def _library() -> ctypes.CDLL:
    from fastrot.fmu import build_sensor_library

    library = ctypes.CDLL(str(build_sensor_library()))
    library.fastrot_sensor_model_size.restype = ctypes.c_size_t
    if library.fastrot_sensor_model_size() != ctypes.sizeof(_SensorState):
        raise RuntimeError("fastrot.sensors._SensorState no longer matches sensors/sensor_model.c's SensorModel")
    for name in ("fastrot_sensor_sample", "fastrot_sensor_attitude_at", "fastrot_sensor_velocity_at"):
        getattr(library, name).restype = ctypes.c_int
    library.fastrot_sensor_sample.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p)
    library.fastrot_sensor_attitude_at.argtypes = (ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p)
    library.fastrot_sensor_velocity_at.argtypes = (ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p)
    return library


class _NoiseStream:
    """Scaled standard normals for the C model, drawn a block of rows per NumPy call into a buffer
    it reads. Each stream has a generator of its own, so drawing a block before it is needed gives
    the rows drawing it when needed would."""

    def __init__(self, generator: np.random.Generator, scale, block_rows: int, block: _NoiseBlock) -> None:
        self.generator = generator
        self.scale = np.asarray(scale, dtype=float)
        self.rows = np.empty((block_rows, len(self.scale)))
        self.block = block
        block.rows = self.rows.ctypes.data_as(_DOUBLE_POINTER)
        block.count = block_rows
        self.refill()

    def refill(self) -> None:
        np.multiply(self.generator.standard_normal(self.rows.shape), self.scale, out=self.rows)
        self.block.next = 0


class SensorSample:
    """One IMU step's readings; `values` is what the estimator FMU takes, in its input order, and
    `mag_count` / `gps_count` count the magnetometer samples and GPS fixes delivered so far;
    `gps_position` is the latest fix's position (latitude, longitude in rad, altitude in m)."""

    __slots__ = ("values", "gyro", "accel", "mag", "gps_velocity", "gps_position", "_state")

    def __init__(self, state: _SensorState) -> None:
        # gyro(3) rad/s, accel(3) m/s², mag(3) µT, airspeed m/s, GPS velocity(3) m/s NED
        self.values = np.zeros(13)
        self.gyro = self.values[0:3]
        self.accel = self.values[3:6]
        self.mag = self.values[6:9]
        self.gps_velocity = self.values[10:13]
        # the latest fix's latitude, longitude (rad) and altitude (m); not an estimator input
        self.gps_position = np.ctypeslib.as_array(state.gpsPosition)
        self._state = state

    @property
    def airspeed(self) -> float:
        return float(self.values[9])

    @property
    def mag_count(self) -> int:
        return self._state.magCount

    @property
    def gps_count(self) -> int:
        return self._state.gpsCount


# Where the sampled quantities sit in Truth.values.
_TRUTH_INDEX = {name: start for name, start, _ in TRUTH_LAYOUT}


class SensorModel:
    """The board's sensors; call `sample(truth)` once per IMU step, in time order.

    `config` holds every key of CONFIG_KEYS as used (given, default or drawn), in the keys' units,
    so a run can record the chip it flew with. For metrics and tests: `true_gyro_scale` (per-axis
    s_i), `true_gyro_matrix`, `true_gyro_bias` (rad/s), `true_accel_matrix`, `true_accel_bias`,
    `accel_offset` (what the power-up calibration subtracts), `earth_field_ned` (µT).

    The per-sample arithmetic runs in C (sensors/sensor_model.c, on a `_SensorState` this object
    owns, with the buffers it points to); everything else is here.
    """

    def __init__(self, config: dict | None, seed: int, imu_rate_hz: float) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"sensors: seed must be a non-negative integer, got {seed!r}")
        if isinstance(imu_rate_hz, bool) or not isinstance(imu_rate_hz, (int, float)) or not (
            math.isfinite(imu_rate_hz) and imu_rate_hz > 0
        ):
            raise ValueError(f"sensors: imu_rate_hz must be a positive finite number, got {imu_rate_hz!r}")
        # (spawn(n)'s first children do not depend on n: adding a stream leaves the others alone)
        chip, imu_noise, mag_noise, gps_noise, gps_position_noise = (
            np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(seed).spawn(5))
        self.config = resolve_config(config, chip)
        c = self.config
        self.imu_rate_hz = float(imu_rate_hz)
        dt = 1.0 / self.imu_rate_hz
        bandwidth_root = math.sqrt(0.5 * self.imu_rate_hz)
        state = self._state = _SensorState()

        self.true_gyro_matrix = np.eye(3) + np.diag(c["gyro_scale_pct"]) / 100.0 + np.array(c["gyro_cross_axis_pct"]) / 100.0
        self.true_gyro_scale = np.diag(self.true_gyro_matrix) - 1.0
        self.true_gyro_bias = np.radians(c["gyro_bias_dps"])
        gyro_offset = self.true_gyro_bias if c["gyro_power_up_calibration"] else np.zeros(3)
        state.gyro = _Triaxial.of(
            self.true_gyro_matrix, self.true_gyro_bias - gyro_offset, c["gyro_range_dps"] * _DEG, c["gyro_lsb_dps"] * _DEG
        )

        self.true_accel_matrix = np.eye(3) + np.diag(c["accel_scale_pct"]) / 100.0 + np.array(c["accel_cross_axis_pct"]) / 100.0
        self.true_accel_bias = np.array(c["accel_bias_mps2"])
        level = np.array([0.0, 0.0, -STANDARD_GRAVITY])
        roll, pitch = c["power_up_roll_deg"] * _DEG, c["power_up_pitch_deg"] * _DEG
        # Rᵀ (0, 0, -g) for a board at (roll, pitch): -g times the third row of R.
        power_up_force = -STANDARD_GRAVITY * np.array(
            [-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)]
        )
        if c["accel_power_up_calibration"]:
            self.accel_offset = self.true_accel_matrix @ power_up_force + self.true_accel_bias - level
        else:
            self.accel_offset = np.zeros(3)
        state.accel = _Triaxial.of(
            self.true_accel_matrix, self.true_accel_bias - self.accel_offset, c["accel_range_mps2"], c["accel_lsb_mps2"]
        )
        state.imuPosition[:] = [float(v) for v in c["imu_position_m"]]
        state.hasLeverArm = any(v != 0.0 for v in c["imu_position_m"])

        # per IMU step: gyro noise (3), gyro walk (3), accel noise (3), accel walk (3), airspeed noise (1)
        noise_scale = (
            [c["gyro_noise_density_dps_per_sqrt_hz"] * _DEG * bandwidth_root] * 3
            + [c["gyro_bias_walk_dps_per_sqrt_s"] * _DEG * math.sqrt(dt)] * 3
            + [c["accel_noise_density_mps2_per_sqrt_hz"] * bandwidth_root] * 3
            + [c["accel_bias_walk_mps2_per_sqrt_s"] * math.sqrt(dt)] * 3
            + [c["airspeed_noise_mps"]]
        )
        self._noise = {
            _NEED_IMU_NOISE: _NoiseStream(imu_noise, noise_scale, 2048, state.imuNoise),
            _NEED_MAG_NOISE: _NoiseStream(mag_noise, [c["mag_noise_ut"]] * 3, 256, state.magNoise),
            _NEED_GPS_NOISE: _NoiseStream(gps_noise, c["gps_velocity_noise_mps"], 256, state.gpsNoise),
            _NEED_GPS_POSITION_NOISE: _NoiseStream(gps_position_noise, [1.0] * 3, 256, state.gpsPositionNoise),
        }
        state.airspeedThreshold = c["airspeed_threshold_mps"]

        declination, inclination = c["mag_declination_deg"] * _DEG, c["mag_inclination_deg"] * _DEG
        self.earth_field_ned = c["mag_intensity_ut"] * np.array(
            [math.cos(inclination) * math.cos(declination), math.cos(inclination) * math.sin(declination), math.sin(inclination)]
        )
        state.mag = _Triaxial.of(c["mag_soft_iron"], c["mag_hard_iron_ut"], c["mag_range_ut"], c["mag_lsb_ut"])
        state.earthField[:] = self.earth_field_ned.tolist()
        self.mag_period = 1.0 / c["mag_rate_hz"]
        self.mag_latency = state.magLatency = c["mag_latency_s"]
        state.magSchedule.period = self.mag_period
        self.gps_latency = state.gpsLatency = c["gps_latency_s"]
        state.hasGps = c["gps_rate_hz"] > 0.0
        state.gpsSchedule.period = 1.0 / c["gps_rate_hz"] if state.hasGps else 0.0
        state.gpsPositionSigma[:] = c["gps_position_error_m"]
        state.gpsPositionDecay = math.exp(-state.gpsSchedule.period / c["gps_position_error_time_s"])
        for field, name in _TRUTH_FIELDS.items():
            setattr(state, f"truth{field}", _TRUTH_INDEX[name])
        # The truth's history for the latencies: twice the longer latency's worth of steps plus a
        # margin, so a caller stepping somewhat faster than imu_rate_hz is still covered.
        latency = max(self.mag_latency, self.gps_latency if state.hasGps else 0.0)
        size = int(math.ceil(2.0 * latency * self.imu_rate_hz)) + 4
        self._history = (np.zeros(size), np.zeros((size, 9)), np.zeros((size, 3)), np.zeros((size, 3)))
        state.historyTime, state.historyDcm, state.historyVelocity, state.historyPosition = (
            buffer.ctypes.data_as(_DOUBLE_POINTER) for buffer in self._history)
        state.historySize = size
        state.historyHead = -1
        state.lastTime = -math.inf

        library = _library()
        self._sample_c = library.fastrot_sensor_sample
        self._attitude_at = library.fastrot_sensor_attitude_at
        self._velocity_at = library.fastrot_sensor_velocity_at
        self._state_pointer = ctypes.addressof(state)
        self._sample = SensorSample(state)
        self._sample_pointer = self._sample.values.ctypes.data
        self._truth_values = None
        self._truth_pointer = None

    def sample(self, truth: Truth) -> SensorSample:
        """The readings at `truth.time`; updates and returns the same SensorSample every call."""
        if truth.values is not self._truth_values:
            self._truth_values = truth.values
            self._truth_pointer = truth.values.ctypes.data
        time = float(truth.time)
        result = self._sample_c(self._state_pointer, self._truth_pointer, time, self._sample_pointer)
        if result:
            self.settle(result, time)
        return self._sample

    @property
    def sample_arguments(self) -> tuple[int, int, int, int, int]:
        """For a caller that samples from C (fastrot.cosim): the addresses of fastrot_sensor_sample,
        of the model's state and sample buffer, and of its magnetometer and GPS delivery counters.
        A nonzero result of a sample is handed to `settle`."""
        return (ctypes.cast(self._sample_c, ctypes.c_void_p).value, self._state_pointer, self._sample_pointer,
                self._state_pointer + _SensorState.magCount.offset, self._state_pointer + _SensorState.gpsCount.offset)

    def settle(self, result: int, time: float) -> None:
        """After a sample at `time` that returned `result` (nonzero): raise its error, or refill
        the noise streams it used up."""
        state = self._state
        if result == _ERROR_TIME_ORDER:
            raise ValueError(f"sensors: sample times must increase, got {time} after {state.lastTime}")
        if result == _ERROR_HISTORY_SHORT:
            raise ValueError(
                f"sensors: the truth at t = {time} s minus the latency is older than the remembered history; "
                f"call sample() once per IMU step at imu_rate_hz = {self.imu_rate_hz}"
            )
        if result == _ERROR_NO_NOISE:
            raise RuntimeError("sensors: a noise block was used up and not refilled (settle() was not called)")
        for bit, stream in self._noise.items():
            if result & bit:
                stream.refill()

    def attitude_at(self, time: float) -> np.ndarray:
        """The truth attitude at `time`, interpolated (at constant body rate) between the
        remembered steps either side."""
        attitude = np.empty((3, 3))
        self._look_up(self._attitude_at, time, attitude)
        return attitude

    def velocity_at(self, time: float) -> list:
        """The truth velocity (NED) at `time`, interpolated linearly between the remembered steps."""
        velocity = np.empty(3)
        self._look_up(self._velocity_at, time, velocity)
        return velocity.tolist()

    def _look_up(self, function, time: float, out: np.ndarray) -> None:
        if self._state.historyCount == 0:
            raise ValueError("sensors: nothing sampled yet")
        if not function(self._state_pointer, time, out.ctypes.data):
            raise ValueError(f"sensors: t = {time} s is older than the remembered history")
