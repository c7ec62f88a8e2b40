"""The seed's bench rig: a board on a record player, as a kinematic plant with closed-form truth.

The rig is a chain of rotations, outermost first (each maps the inner frame to the outer one):

    R = Rz(heading(t)) · Rx(tilt(t)) · Ry(platter_pitch) · Rx(platter_roll)
        · Rz(spin(t)) · Rz(board_yaw) · Ry(board_pitch) · Rx(board_roll)

- `heading(t)`: the turntable as a whole turned about the earth vertical (the seed's final test
  rotates it 360° "slowly around the vertical", Figure 16);
- `tilt(t)`: the turntable rolled about its own forward (x) axis; 90° puts it "onto its side" with
  the spindle horizontal (Figure 15);
- `platter_roll`, `platter_pitch`: a platter that is not quite level on its base (fixed);
- `spin(t)`: the platter angle about the spindle (platter z, down when level). Positive rpm turns
  the platter clockwise seen from above, as a record player does;
- `board_*`: how the board sits on the platter (the seed's 1.5° velcro tilt is `board_roll_deg`).

Profiles are lists of breakpoints, linear in between, held before the first and after the last;
two breakpoints at the same time make a step:

    speed_profile   = [{time_s, rpm}, ...]          the spin *rate*, ramped linearly; the platter
                                                    angle is its exact integral (piecewise quadratic)
    tilt_profile    = [{time_s, tilt_deg}, ...]     the tilt *angle*, moved at constant rate
    heading_profile = [{time_s, heading_deg}, ...]  the heading *angle*, moved at constant rate

For example the seed's final test, 78 RPM throughout, onto its side at 120–125 s, one slow turn
about the vertical at 130–190 s:

    speed_profile = [{time_s = 0, rpm = 0}, {time_s = 2, rpm = 78}]
    tilt_profile = [{time_s = 120, tilt_deg = 0}, {time_s = 125, tilt_deg = 90}]
    heading_profile = [{time_s = 130, heading_deg = 0}, {time_s = 190, heading_deg = 360}]

Truth is evaluated in closed form at exactly the requested time (nothing is integrated): body rates
and angular acceleration come from the analytic derivative of the chain. A speed ramp gives a
finite angular acceleration; the corners of the tilt and heading profiles are instantaneous rate
changes whose (impulsive) angular acceleration is not represented. With `radius_m` the board sits
that far from the spindle along the platter's x axis and feels the centripetal and tangential
acceleration; position and velocity are those of the board relative to the spindle, in still air.
The gyro truth is the inertial rate: the earth's rotation is included unless `earth_rotation` is
false.
"""

from __future__ import annotations

import bisect
import math
import numbers

from fastrot.plant import STANDARD_GRAVITY, Plant, PlantStatus

EARTH_ROTATION_RATE = 7.2921150e-5  # rad/s, sidereal (IERS / WGS 84 value)
RPM = 2.0 * math.pi / 60.0  # rad/s per rev/min


class PiecewiseLinearProfile:
    """A value linear between breakpoints (t_i, v_i), held outside them, with exact slope and integral."""

    def __init__(self, times: list[float], values: list[float]) -> None:
        if len(times) != len(values):
            raise ValueError("profile: times and values differ in length")
        if any(b < a for a, b in zip(times, times[1:])):
            raise ValueError(f"profile: breakpoint times must not decrease, got {times}")
        self.times = [float(t) for t in times]
        self.values = [float(v) for v in values]
        # integral from the first breakpoint to each breakpoint (trapezoids are exact for linear pieces)
        self._cumulative = [0.0]
        for i in range(1, len(times)):
            width = self.times[i] - self.times[i - 1]
            self._cumulative.append(self._cumulative[-1] + 0.5 * width * (self.values[i] + self.values[i - 1]))
        self._integral_at_zero = self._integral_from_first(0.0)

    def _segment(self, time: float) -> tuple[int, float, float]:
        """(index of the breakpoint the piece starts at, its start value, its slope); index -1 before the first."""
        count = len(self.times)
        if count == 0:
            return -1, 0.0, 0.0
        index = bisect.bisect_right(self.times, time) - 1
        if index < 0:
            return -1, self.values[0], 0.0
        if index == count - 1:
            return index, self.values[index], 0.0
        # bisect_right skips zero-width (step) pieces, so this width is positive
        width = self.times[index + 1] - self.times[index]
        return index, self.values[index], (self.values[index + 1] - self.values[index]) / width

    def _integral_from_first(self, time: float, segment: tuple[int, float, float] | None = None) -> float:
        index, start_value, slope = self._segment(time) if segment is None else segment
        if index < 0:
            return 0.0 if not self.times else start_value * (time - self.times[0])
        elapsed = time - self.times[index]
        return self._cumulative[index] + start_value * elapsed + 0.5 * slope * elapsed * elapsed

    def evaluate(self, time: float) -> tuple[float, float, float]:
        """(value, slope, integral from t = 0) at `time`."""
        segment = self._segment(time)
        index, start_value, slope = segment
        value = start_value if index < 0 else start_value + slope * (time - self.times[index])
        return value, slope, self._integral_from_first(time, segment) - self._integral_at_zero


def _profile_from_entries(key: str, entries, value_key: str, scale: float) -> PiecewiseLinearProfile:
    """Parse [{time_s, <value_key>}, ...] into a profile with values multiplied by `scale` (to SI)."""
    if not isinstance(entries, (list, tuple)):
        raise ValueError(f"{key}: expected a list of {{time_s, {value_key}}} breakpoints, got {entries!r}")
    times, values = [], []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise ValueError(f"{key}[{i}]: expected a table {{time_s, {value_key}}}, got {entry!r}")
        for name in entry:
            if name not in ("time_s", value_key):
                raise ValueError(f"{key}[{i}]: unknown key {name!r} (expected 'time_s' and {value_key!r})")
        for name in ("time_s", value_key):
            if name not in entry:
                raise ValueError(f"{key}[{i}]: missing {name!r}")
        times.append(_finite(f"{key}[{i}].time_s", entry["time_s"]))
        values.append(_finite(f"{key}[{i}].{value_key}", entry[value_key]) * scale)
    try:
        return PiecewiseLinearProfile(times, values)
    except ValueError as error:
        raise ValueError(f"{key}: {error}") from None


def _finite(key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{key}: expected a finite number, got {value!r}")
    return float(value)


# key -> default; keys in SI unless the suffix says otherwise
_DEFAULTS = {
    "speed_profile": [],
    "tilt_profile": [],
    "heading_profile": [],
    "platter_roll_deg": 0.0,
    "platter_pitch_deg": 0.0,
    "board_roll_deg": 0.0,
    "board_pitch_deg": 0.0,
    "board_yaw_deg": 0.0,
    "radius_m": 0.0,
    "latitude_deg": 0.0,
    "longitude_deg": 0.0,
    "altitude_m": 0.0,
    "earth_rotation": True,
    "dt_s": 0.001,
}


class Turntable(Plant):
    """The record-player rig of the seed; keyword arguments as in the module docstring.

    Keys: `speed_profile`, `tilt_profile`, `heading_profile` (see above); `platter_roll_deg`,
    `platter_pitch_deg`; `board_roll_deg`, `board_pitch_deg`, `board_yaw_deg`; `radius_m` (board
    centre from the spindle); `latitude_deg`, `longitude_deg`, `altitude_m` (where the bench is);
    `earth_rotation` (include the earth's rate in the gyro truth, default true); `dt_s` (the
    resolution the loop may step at; the truth is exact at any time). `set_controls` is ignored.
    """

    def __init__(self, **config) -> None:
        super().__init__()
        for key in config:
            if key not in _DEFAULTS:
                raise ValueError(f"unknown turntable key {key!r} (known: {', '.join(_DEFAULTS)})")
        settings = {**_DEFAULTS, **config}

        self.speed = _profile_from_entries("speed_profile", settings["speed_profile"], "rpm", RPM)
        self.tilt = _profile_from_entries("tilt_profile", settings["tilt_profile"], "tilt_deg", math.pi / 180.0)
        self.heading = _profile_from_entries(
            "heading_profile", settings["heading_profile"], "heading_deg", math.pi / 180.0
        )

        def angle(key: str) -> float:
            return math.radians(_finite(key, settings[key]))

        def rows(rotation, key: str) -> tuple:
            return rotation(math.cos(angle(key)), math.sin(angle(key)))

        # fixed parts of the chain, as 9 floats row-major (see _times_matrix)
        self._platter_mount = _times_matrix(rows(_rot_y_rows, "platter_pitch_deg"), rows(_rot_x_rows, "platter_roll_deg"))
        self._board_mount = _times_matrix(
            rows(_rot_z_rows, "board_yaw_deg"),
            _times_matrix(rows(_rot_y_rows, "board_pitch_deg"), rows(_rot_x_rows, "board_roll_deg")))
        self.radius = _finite("radius_m", settings["radius_m"])
        if self.radius < 0.0:
            raise ValueError(f"radius_m: must be >= 0, got {self.radius}")
        self.dt = _finite("dt_s", settings["dt_s"])
        if self.dt <= 0.0:
            raise ValueError(f"dt_s: must be > 0, got {self.dt}")
        if not isinstance(settings["earth_rotation"], bool):
            raise ValueError(f"earth_rotation: expected true or false, got {settings['earth_rotation']!r}")

        latitude = angle("latitude_deg")
        if abs(latitude) > math.pi / 2:
            raise ValueError(f"latitude_deg: must be within [-90, 90], got {settings['latitude_deg']}")
        self.truth.latitude = latitude
        self.truth.longitude = angle("longitude_deg")
        self.truth.altitude = _finite("altitude_m", settings["altitude_m"])
        self.truth.height_agl = 0.0  # on the bench
        rate = EARTH_ROTATION_RATE if settings["earth_rotation"] else 0.0
        self._earth_rate_ned = (rate * math.cos(latitude), 0.0, -rate * math.sin(latitude))
        self.advance(0.0)

    def joint_angles(self, time: float) -> dict[str, tuple[float, float, float]]:
        """(angle rad, rate rad/s, acceleration rad/s²) of the moving joints at `time`."""
        rate, acceleration, spin = self.speed.evaluate(time)
        tilt, tilt_rate, _ = self.tilt.evaluate(time)
        heading, heading_rate, _ = self.heading.evaluate(time)
        return {
            "heading": (heading, heading_rate, 0.0),
            "tilt": (tilt, tilt_rate, 0.0),
            "spin": (spin, rate, acceleration),
        }

    def advance(self, time: float) -> PlantStatus:
        """Set the truth to its closed-form value at exactly `time` (s)."""
        time = _finite("time", time)
        joints = self.joint_angles(time)
        heading, heading_rate, _ = joints["heading"]
        tilt, tilt_rate, _ = joints["tilt"]
        spin, spin_rate, spin_acceleration = joints["spin"]

        # Walk the chain outside-in. For a joint M about a fixed axis a with angle α, the inner
        # frame's rate is w_in = Mᵀ w_out + a α̇ and its angular acceleration (the time derivative
        # of its body-axis components) is ẇ_in = Mᵀ ẇ_out + w_in × (a α̇) + a α̈. Rates here are
        # relative to the earth; the earth's own rate is added at the end. Vectors are tuples of
        # floats: at this size plain arithmetic is several times faster than NumPy calls.
        rate, rate_dot = (0.0, 0.0, heading_rate), (0.0, 0.0, 0.0)
        tilt_cos, tilt_sin = math.cos(tilt), math.sin(tilt)
        joint_rate = (tilt_rate, 0.0, 0.0)
        rate = _add(_transpose_rot_x(tilt_cos, tilt_sin, rate), joint_rate)
        rate_dot = _add(_transpose_rot_x(tilt_cos, tilt_sin, rate_dot), _cross(rate, joint_rate))
        rate, rate_dot = _transpose_times(self._platter_mount, rate), _transpose_times(self._platter_mount, rate_dot)
        spin_cos, spin_sin = math.cos(spin), math.sin(spin)
        joint_rate = (0.0, 0.0, spin_rate)
        rate = _add(_transpose_rot_z(spin_cos, spin_sin, rate), joint_rate)
        rate_dot = _add(_transpose_rot_z(spin_cos, spin_sin, rate_dot), _cross(rate, joint_rate))
        platter_rate, platter_rate_dot = rate, _add(rate_dot, (0.0, 0.0, spin_acceleration))
        rate, rate_dot = _transpose_times(self._board_mount, platter_rate), _transpose_times(self._board_mount, platter_rate_dot)

        # Rotation matrices as 9 floats, row-major, for the same reason.
        platter_rotation = _times_matrix(
            _times_matrix(_rot_z_rows(math.cos(heading), math.sin(heading)), _rot_x_rows(tilt_cos, tilt_sin)),
            _times_matrix(self._platter_mount, _rot_z_rows(spin_cos, spin_sin)))
        rotation = _times_matrix(platter_rotation, self._board_mount)

        # The board centre at radius r on the platter's x axis: p = R_p r x̂, so
        # v = R_p (w_p × r x̂) and a = R_p (w_p × (w_p × r x̂) + ẇ_p × r x̂).
        arm = (self.radius, 0.0, 0.0)
        spin_velocity = _cross(platter_rate, arm)
        acceleration_platter = _add(_cross(platter_rate, spin_velocity), _cross(platter_rate_dot, arm))
        velocity_ned = _times(platter_rotation, spin_velocity)
        force_ned = _add(_times(platter_rotation, acceleration_platter), (0.0, 0.0, -STANDARD_GRAVITY))

        # Inertial rate = relative rate + the earth's rate seen in body axes; the latter's
        # body-axis components change as d(Rᵀ Ω)/dt = -w × (Rᵀ Ω).
        earth_rate_body = _transpose_times(rotation, self._earth_rate_ned)

        speed = math.sqrt(velocity_ned[0] ** 2 + velocity_ned[1] ** 2 + velocity_ned[2] ** 2)
        alpha = beta = 0.0
        if speed > 0.0:
            velocity_body = _transpose_times(rotation, velocity_ned)
            alpha = math.atan2(velocity_body[2], velocity_body[0])
            beta = math.asin(max(-1.0, min(1.0, velocity_body[1] / speed)))
        truth = self.truth
        truth.time = time
        radius = self.radius
        # the whole moving part of the truth buffer in one assignment (layout: fastrot.plant)
        truth.values[:24] = (
            *rotation, *_add(rate, earth_rate_body), *_add(rate_dot, _cross(earth_rate_body, rate)),
            *_transpose_times(rotation, force_ned), *velocity_ned,
            platter_rotation[0] * radius, platter_rotation[3] * radius, platter_rotation[6] * radius)
        truth.values[28:31] = (speed, alpha, beta)  # still air
        return self.status

    def set_controls(self, aileron: float, elevator: float, rudder: float) -> None:
        """The rig has no control surfaces."""


def _add(a: tuple, b: tuple) -> tuple:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _transpose_rot_x(c: float, s: float, v: tuple) -> tuple:
    """Rx(angle)ᵀ v, given the angle's cosine and sine."""
    return (v[0], c * v[1] + s * v[2], -s * v[1] + c * v[2])


def _transpose_rot_z(c: float, s: float, v: tuple) -> tuple:
    """Rz(angle)ᵀ v, given the angle's cosine and sine."""
    return (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])


def _rot_x_rows(c: float, s: float) -> tuple:
    """Rx(angle) as 9 floats, row-major, given the angle's cosine and sine."""
    return (1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)


def _rot_y_rows(c: float, s: float) -> tuple:
    """Ry(angle) as 9 floats, row-major, given the angle's cosine and sine."""
    return (c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)


def _rot_z_rows(c: float, s: float) -> tuple:
    """Rz(angle) as 9 floats, row-major, given the angle's cosine and sine."""
    return (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)


def _times_matrix(a: tuple, b: tuple) -> tuple:
    """A B for 3 x 3 matrices given row-major as 9 floats (written out: a loop costs twice as much)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    )


def _times(m: tuple, v: tuple) -> tuple:
    """M v for M given row-major as 9 floats."""
    return (
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    )


def _transpose_times(m: tuple, v: tuple) -> tuple:
    """Mᵀ v for M given row-major as 9 floats."""
    return (
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    )
