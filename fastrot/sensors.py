"""From the plant's truth to what the autopilot's chips report: gyro, accelerometer, magnetometer, airspeed, GPS.

Deterministic from a seed: the chip's fixed errors (drawn where the configuration leaves them out)
and every noise stream come from `numpy.random.Generator`s spawned from one `SeedSequence(seed)`,
so the same configuration and seed give bit-identical samples.

Measurement models (body = the board's FRD axes, conventions in shared/CONVENTIONS.md):

    gyro   = q(sat(M_g ω + b_g − o_g + w_g(t) + n_g))
    accel  = q(sat(M_a f_imu + b_a − o_a + w_a(t) + n_a)),   f_imu = f + ω̇ × r + ω × (ω × r)
    mag    = q(sat(S Rᵀ(t − latency) m_ned + h + n_m))        delivered at mag_rate_hz, held between
    airspeed = V + n_V, or 0 below airspeed_threshold_mps
    gps    = v_ned(t − gps_latency) + n_v                     delivered at gps_rate_hz (0: no GPS), held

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
(interpolated linearly), and `gps_count` counts its fixes (0 without a GPS).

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
  0.1 m/s and the 0.1 s latency are estimates. No GPS unless gps_rate_hz is set (MatrixPilot's
  u-blox runs at 4 Hz).
Estimates, not datasheet figures (the datasheets give none): the bias random walks (a drift of
≈0.05 °/s and ≈2 mg over 10 minutes at constant temperature, small against the datasheet's
temperature ranges of ±20 °/s and ±35 mg), the airspeed noise and threshold. Installation errors (hard and
soft iron, IMU lever arm, power-up tilt) default to none: they belong to the scenario.
"""

from __future__ import annotations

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
}

# Keys that must be strictly positive, and those that must not be negative.
_POSITIVE = ("gyro_range_dps", "accel_range_mps2", "mag_range_ut", "mag_rate_hz", "mag_intensity_ut")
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
        "gps_velocity_noise_mps": zero3[:],
    }


def _validated(key: str, value, shape):
    """The value of `key` as float / tuple / nested tuple / bool, or a ValueError naming the key."""
    if shape is bool:
        if not isinstance(value, bool):
            raise ValueError(f"sensors.{key}: expected true or false, got {value!r}")
        return value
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
    if min(resolved["gps_velocity_noise_mps"]) < 0.0:
        raise ValueError(f"sensors.gps_velocity_noise_mps: must be >= 0, got {resolved['gps_velocity_noise_mps']}")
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


def _axis_angle_log(rotation: np.ndarray) -> np.ndarray:
    """The rotation vector φ with exp([φ×]) = rotation (angle below π)."""
    skew = np.array((rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]))
    sine2 = float(np.linalg.norm(skew))  # 2 sin(angle)
    angle = math.atan2(0.5 * sine2, 0.5 * (float(np.trace(rotation)) - 1.0))
    if sine2 < 1e-12:
        return 0.5 * skew  # angle ≈ sin(angle)
    return skew * (angle / sine2)


def _axis_angle_exp(vector: np.ndarray) -> np.ndarray:
    """Rodrigues' formula."""
    angle = float(np.linalg.norm(vector))
    skew = np.array(((0.0, -vector[2], vector[1]), (vector[2], 0.0, -vector[0]), (-vector[1], vector[0], 0.0)))
    if angle < 1e-12:
        return np.eye(3) + skew
    return np.eye(3) + (math.sin(angle) / angle) * skew + ((1.0 - math.cos(angle)) / angle**2) * (skew @ skew)


def interpolate_rotation(first: np.ndarray, second: np.ndarray, fraction: float) -> np.ndarray:
    """The rotation a `fraction` of the way from `first` to `second` at constant body rate."""
    return first @ _axis_angle_exp(fraction * _axis_angle_log(first.T @ second))


class _TriaxialSensor:
    """M x + bias (+ random walk) + noise, saturated and quantised, in plain float arithmetic.

    Called at IMU rate on 3-vectors: NumPy's per-call overhead on arrays this small costs more
    than the arithmetic, so the matrix and state are Python floats.
    """

    def __init__(self, matrix, bias, value_range: float, lsb: float) -> None:
        self.m = [float(v) for row in matrix for v in row]
        self.bias = [float(v) for v in bias]
        self.range = value_range
        self.lsb = lsb

    def measure(self, x: float, y: float, z: float, nx: float, ny: float, nz: float) -> tuple:
        m, b = self.m, self.bias
        high = self.range
        low = -high
        # written out per axis: a helper call per axis costs more than the arithmetic
        ox = m[0] * x + m[1] * y + m[2] * z + b[0] + nx
        oy = m[3] * x + m[4] * y + m[5] * z + b[1] + ny
        oz = m[6] * x + m[7] * y + m[8] * z + b[2] + nz
        ox = high if ox > high else (low if ox < low else ox)
        oy = high if oy > high else (low if oy < low else oy)
        oz = high if oz > high else (low if oz < low else oz)
        lsb = self.lsb
        if lsb > 0.0:
            return round(ox / lsb) * lsb, round(oy / lsb) * lsb, round(oz / lsb) * lsb
        return ox, oy, oz


class SensorSample:
    """One IMU step's readings; `values` is what the estimator FMU takes, in its input order."""

    __slots__ = ("values", "gyro", "accel", "mag", "gps_velocity", "mag_count", "gps_count")

    def __init__(self) -> None:
        # gyro(3) rad/s, accel(3) m/s², mag(3) µT, airspeed m/s, GPS velocity(3) m/s NED
        self.values = np.zeros(13)
        self.gyro = self.values[0:3]
        self.accel = self.values[3:6]
        self.mag = self.values[6:9]
        self.gps_velocity = self.values[10:13]
        self.mag_count = 0
        self.gps_count = 0

    @property
    def airspeed(self) -> float:
        return float(self.values[9])


# Where the sampled quantities sit in Truth.values.
_TRUTH_INDEX = {name: start for name, start, _ in TRUTH_LAYOUT}
_DCM, _RATE = _TRUTH_INDEX["dcm"], _TRUTH_INDEX["body_rate"]
_ANGULAR_ACCEL, _FORCE = _TRUTH_INDEX["body_angular_accel"], _TRUTH_INDEX["specific_force"]
_AIRSPEED, _VELOCITY = _TRUTH_INDEX["airspeed"], _TRUTH_INDEX["velocity_ned"]


class _NoiseRows:
    """Scaled standard normals served one row at a time, drawn a block of rows per NumPy call."""

    def __init__(self, generator: np.random.Generator, scale, block_rows: int) -> None:
        self.generator = generator
        self.scale = np.asarray(scale, dtype=float)
        self.block_rows = block_rows
        self.rows: list = []
        self.next_row = 0

    def next(self) -> list:
        if self.next_row == len(self.rows):
            block = self.generator.standard_normal((self.block_rows, len(self.scale))) * self.scale
            self.rows = block.tolist()
            self.next_row = 0
        row = self.rows[self.next_row]
        self.next_row += 1
        return row


class SensorModel:
    """The board's sensors; call `sample(truth)` once per IMU step, in time order.

    `config` holds every key of CONFIG_KEYS as used (given, default or drawn), in the keys' units,
    so a run can record the chip it flew with. For metrics and tests: `true_gyro_scale` (per-axis
    s_i), `true_gyro_matrix`, `true_gyro_bias` (rad/s), `true_accel_matrix`, `true_accel_bias`,
    `accel_offset` (what the power-up calibration subtracts), `earth_field_ned` (µT).
    """

    def __init__(self, config: dict | None, seed: int, imu_rate_hz: float) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"sensors: seed must be a non-negative integer, got {seed!r}")
        if isinstance(imu_rate_hz, bool) or not isinstance(imu_rate_hz, (int, float)) or not (
            math.isfinite(imu_rate_hz) and imu_rate_hz > 0
        ):
            raise ValueError(f"sensors: imu_rate_hz must be a positive finite number, got {imu_rate_hz!r}")
        # (spawn(n)'s first children do not depend on n: adding a stream leaves the others alone)
        chip, imu_noise, mag_noise, gps_noise = (
            np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(seed).spawn(4))
        self.config = resolve_config(config, chip)
        c = self.config
        self.imu_rate_hz = float(imu_rate_hz)
        dt = 1.0 / self.imu_rate_hz
        bandwidth_root = math.sqrt(0.5 * self.imu_rate_hz)

        self.true_gyro_matrix = np.eye(3) + np.diag(c["gyro_scale_pct"]) / 100.0 + np.array(c["gyro_cross_axis_pct"]) / 100.0
        self.true_gyro_scale = np.diag(self.true_gyro_matrix) - 1.0
        self.true_gyro_bias = np.radians(c["gyro_bias_dps"])
        gyro_offset = self.true_gyro_bias if c["gyro_power_up_calibration"] else np.zeros(3)
        self.gyro = _TriaxialSensor(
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
        self.accel = _TriaxialSensor(
            self.true_accel_matrix, self.true_accel_bias - self.accel_offset, c["accel_range_mps2"], c["accel_lsb_mps2"]
        )
        self.imu_position = [float(v) for v in c["imu_position_m"]]
        self._has_lever_arm = any(v != 0.0 for v in self.imu_position)

        # per IMU step: gyro noise (3), gyro walk (3), accel noise (3), accel walk (3), airspeed noise (1)
        noise_scale = (
            [c["gyro_noise_density_dps_per_sqrt_hz"] * _DEG * bandwidth_root] * 3
            + [c["gyro_bias_walk_dps_per_sqrt_s"] * _DEG * math.sqrt(dt)] * 3
            + [c["accel_noise_density_mps2_per_sqrt_hz"] * bandwidth_root] * 3
            + [c["accel_bias_walk_mps2_per_sqrt_s"] * math.sqrt(dt)] * 3
            + [c["airspeed_noise_mps"]]
        )
        self._imu_noise = _NoiseRows(imu_noise, noise_scale, block_rows=2048)
        self._airspeed_threshold = c["airspeed_threshold_mps"]

        declination, inclination = c["mag_declination_deg"] * _DEG, c["mag_inclination_deg"] * _DEG
        self.earth_field_ned = c["mag_intensity_ut"] * np.array(
            [math.cos(inclination) * math.cos(declination), math.cos(inclination) * math.sin(declination), math.sin(inclination)]
        )
        self.mag = _TriaxialSensor(c["mag_soft_iron"], c["mag_hard_iron_ut"], c["mag_range_ut"], c["mag_lsb_ut"])
        self._mag_noise = _NoiseRows(mag_noise, [c["mag_noise_ut"]] * 3, block_rows=256)
        self.mag_period = 1.0 / c["mag_rate_hz"]
        self.mag_latency = c["mag_latency_s"]
        self._mag_schedule = _Schedule(self.mag_period)
        self._gps_noise = _NoiseRows(gps_noise, c["gps_velocity_noise_mps"], block_rows=256)
        self.gps_latency = c["gps_latency_s"]
        self._gps_schedule = _Schedule(1.0 / c["gps_rate_hz"]) if c["gps_rate_hz"] > 0.0 else None
        # Truth history for the latencies, a ring of (time, dcm as 9 floats, velocity as 3): twice
        # the longer latency's worth of steps plus a margin, so a caller stepping somewhat faster
        # than imu_rate_hz is still covered. Plain lists: storing one is a slice, not an array copy.
        latency = max(self.mag_latency, self.gps_latency if self._gps_schedule else 0.0)
        self._history: list = [None] * (int(math.ceil(2.0 * latency * self.imu_rate_hz)) + 4)
        self._history_head = -1
        self._history_count = 0
        self._last_time = -math.inf

        self._sample = SensorSample()

    def sample(self, truth: Truth) -> SensorSample:
        """The readings at `truth.time`; updates and returns the same SensorSample every call."""
        time = float(truth.time)
        if not time > self._last_time:
            raise ValueError(f"sensors: sample times must increase, got {time} after {self._last_time}")
        self._last_time = time
        state = truth.values.tolist()  # one conversion of the flat truth buffer, then plain floats
        n = self._imu_noise.next()

        gyro_bias = self.gyro.bias
        gyro_bias[0] += n[3]
        gyro_bias[1] += n[4]
        gyro_bias[2] += n[5]
        wx, wy, wz = state[_RATE : _RATE + 3]
        gyro = self.gyro.measure(wx, wy, wz, n[0], n[1], n[2])

        fx, fy, fz = state[_FORCE : _FORCE + 3]
        if self._has_lever_arm:
            # f_imu = f + ω̇ × r + ω × (ω × r)
            rx, ry, rz = self.imu_position
            ax, ay, az = state[_ANGULAR_ACCEL : _ANGULAR_ACCEL + 3]
            vx, vy, vz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx  # ω × r
            fx += ay * rz - az * ry + wy * vz - wz * vy
            fy += az * rx - ax * rz + wz * vx - wx * vz
            fz += ax * ry - ay * rx + wx * vy - wy * vx
        accel_bias = self.accel.bias
        accel_bias[0] += n[9]
        accel_bias[1] += n[10]
        accel_bias[2] += n[11]
        values = self._sample.values
        values[0:6] = gyro + self.accel.measure(fx, fy, fz, n[6], n[7], n[8])

        head = self._history_head + 1
        if head == len(self._history):
            head = 0
        self._history[head] = (time, state[_DCM : _DCM + 9], state[_VELOCITY : _VELOCITY + 3])
        self._history_head = head
        if self._history_count < len(self._history):
            self._history_count += 1
        if self._mag_schedule.due(time):
            self._deliver_mag(time)
        if self._gps_schedule is not None and self._gps_schedule.due(time):
            self._deliver_gps(time)

        speed = state[_AIRSPEED] + n[12]
        values[9] = speed if speed >= self._airspeed_threshold else 0.0
        return self._sample

    def _bracket(self, time: float) -> tuple:
        """(older entry, newer entry, fraction of the way from the older to the newer) of the
        remembered steps around `time`; one entry twice and fraction 0 at or beyond either end
        of a history that reaches back to the first truth."""
        history, size = self._history, len(self._history)
        newer = history[self._history_head]
        if time >= newer[0]:
            return newer, newer, 0.0
        index = self._history_head
        for _ in range(self._history_count - 1):
            index = index - 1 if index > 0 else size - 1
            older = history[index]
            if older[0] <= time:
                return older, newer, (time - older[0]) / (newer[0] - older[0])
            newer = older
        if self._history_count < size:
            return newer, newer, 0.0  # before the first truth: hold the first one
        raise ValueError(
            f"sensors: the truth at t = {time} s is older than the remembered history; "
            f"call sample() once per IMU step at imu_rate_hz = {self.imu_rate_hz}"
        )

    def attitude_at(self, time: float) -> np.ndarray:
        """The truth attitude at `time`, interpolated between the remembered steps either side."""
        older, newer, fraction = self._bracket(time)
        if older is newer:
            return np.reshape(newer[1], (3, 3))
        return interpolate_rotation(np.reshape(older[1], (3, 3)), np.reshape(newer[1], (3, 3)), fraction)

    def velocity_at(self, time: float) -> list:
        """The truth velocity (NED) at `time`, interpolated linearly between the remembered steps."""
        older, newer, fraction = self._bracket(time)
        return [a + fraction * (b - a) for a, b in zip(older[2], newer[2])]

    def _deliver_mag(self, time: float) -> None:
        field_body = self.attitude_at(time - self.mag_latency).T @ self.earth_field_ned
        nx, ny, nz = self._mag_noise.next()
        bx, by, bz = field_body.tolist()
        self._sample.values[6:9] = self.mag.measure(bx, by, bz, nx, ny, nz)
        self._sample.mag_count += 1

    def _deliver_gps(self, time: float) -> None:
        noise = self._gps_noise.next()
        self._sample.values[10:13] = [v + n for v, n in zip(self.velocity_at(time - self.gps_latency), noise)]
        self._sample.gps_count += 1


class _Schedule:
    """Deliveries every `period` from the first sample on: `due(time)` is true at the IMU step that
    reaches the next scheduled instant (at most once per step; instants missed when the IMU is
    slower than the sensor are skipped)."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.first_time: float | None = None
        self.next_index = 0

    def due(self, time: float) -> bool:
        if self.first_time is None:
            self.first_time = time
        if time < self.first_time + self.next_index * self.period - 1e-9:
            return False
        self.next_index = int(math.floor((time - self.first_time) / self.period + 1e-9)) + 1
        return True
