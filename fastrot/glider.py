"""JSBSim flying the fastrot sailplane (`aircraft/fastrot_glider`), behind the `Plant` interface.

The integrators are set for fast rotation: JSBSim's defaults (first-order for the body rates and
the attitude) let its own attitude drift by degrees from its own rates within seconds at 500 deg/s,
which would be blamed on the estimator under test. Adams-Bashforth 2 for the rates and Buss'
second-order Lie-group integrator for the attitude, at 400 Hz, keep it within hundredths of a
degree (tests/test_glider.py measures exactly that).

The physics steps and the truth reads run in C (loop/jsbsim_plant.c) on the C++ objects behind
the jsbsim module's Python ones, where this wheel's layout is the one checked for (JSBSimGlider
says how); elsewhere in Python, through the module's API, with the same result.
"""

from __future__ import annotations

import ctypes
import functools
import math
import pathlib
import struct

import jsbsim
import numpy as np

from fastrot.plant import TRUTH_LAYOUT, TRUTH_SIZE, Plant, PlantStatus

FEET = 0.3048  # m
KNOT = 1852.0 / 3600.0  # m/s

# JSBSim's integrator codes (FGPropagate::eIntegrateType)
ADAMS_BASHFORTH_2 = 3
BUSS_2 = 7

#: initial-state keys and their defaults (SI; angles in degrees only where the key says `_deg`/`_dps`)
INITIAL_DEFAULTS = {
    "altitude_m": 300.0,  # above mean sea level
    "terrain_elevation_m": 0.0,  # above mean sea level
    "airspeed_mps": 12.0,  # true airspeed, relative to the air
    "heading_deg": 0.0,  # nose heading and air-relative track, from north (the ground track in calm air)
    "flight_path_deg": -3.0,  # climb angle of the air-relative velocity, negative = descending
    "pitch_deg": 0.0,  # nose pitch; pitch - flight path is the angle of attack when wings are level
    "roll_deg": 0.0,
    "roll_rate_dps": 0.0,  # body rates relative to the earth
    "pitch_rate_dps": 0.0,
    "yaw_rate_dps": 0.0,
    "latitude_deg": 47.0,
    "longitude_deg": 8.0,
}

#: `wind` keys and their defaults: the steady wind, blowing FROM `from_deg` (true, clockwise from
#: north) at `speed_mps` horizontally; `down_mps` is its downward component (negative: rising air)
WIND_DEFAULTS = {"speed_mps": 0.0, "from_deg": 0.0, "down_mps": 0.0}

#: `turbulence` models: JSBSim's atmosphere/turb-type numbers (FGWinds::tType: ttNone 0, ttMilspec 3,
#: ttTustin 4; both of the latter the Dryden spectrum of MIL-F-8785C, discretised two ways)
TURBULENCE_MODELS = {"none": 0, "milspec": 3, "tustin": 4}
#: MIL-F-8785C's named intensities: the probability-of-exceedance curve of its Fig. 7 that JSBSim's
#: atmosphere/turbulence/milspec/severity indexes (1-7: 2e-1, 1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6),
#: and the wind at 20 ft that sets the low-altitude intensity (15, 30, 45 kt), both as JSBSim's
#: FGWinds.h tables them for light, moderate and severe turbulence
TURBULENCE_SEVERITIES = {"light": (3, 15.0 * KNOT), "moderate": (4, 30.0 * KNOT), "severe": (6, 45.0 * KNOT)}
TURBULENCE_KEYS = ("model", "severity", "wind_at_20ft_mps")

#: what _read_truth reads, in its order
_READ_PROPERTIES = (
    "velocities/pi-rad_sec", "velocities/qi-rad_sec", "velocities/ri-rad_sec",
    "accelerations/pidot-rad_sec2", "accelerations/qidot-rad_sec2", "accelerations/ridot-rad_sec2",
    "forces/fbx-total-lbs", "forces/fby-total-lbs", "forces/fbz-total-lbs",
    "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
    "position/lat-geod-rad", "position/long-gc-rad", "position/h-sl-meters", "position/h-agl-ft",
    "velocities/vt-fps", "aero/alpha-rad", "aero/beta-rad", "simulation/sim-time-sec",
    "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
)

#: the surface-command properties set_controls writes: aileron, elevator, rudder
_CONTROL_PROPERTIES = ("fcs/aileron-cmd-norm", "fcs/elevator-cmd-norm", "fcs/rudder-cmd-norm")

#: the fastrot.plant.TRUTH_LAYOUT order that _read_truth writes
_TRUTH_ORDER = ("dcm", "body_rate", "body_angular_accel", "specific_force", "velocity_ned", "position_ned",
                "latitude", "longitude", "altitude", "height_agl", "airspeed", "alpha", "beta")

#: the statuses of loop/jsbsim_plant.c, in its numbering
_STATUS_CODES = (PlantStatus.RUNNING, PlantStatus.GROUND_IMPACT, PlantStatus.DIVERGED)

#: beyond these the state is treated as diverged rather than as flight
MAX_BODY_RATE = 100.0  # rad/s (5700 deg/s)
MAX_AIRSPEED = 250.0  # m/s


def find_jsbsim_root(aircraft: str, package_dir: pathlib.Path | None = None) -> pathlib.Path:
    """The folder whose `aircraft/<aircraft>/<aircraft>.xml` is our model (JSBSim's root dir).

    In an installed wheel, pyproject.toml packages `aircraft/` as `fastrot/data/aircraft`; in a
    source checkout it is the project root (`aircraft/` next to `fastrot/`). `package_dir` is the
    `fastrot` package folder, this module's own by default.
    """
    if not aircraft or "/" in aircraft or "\\" in aircraft or aircraft.startswith("."):
        # a name inside the aircraft folders, never a path to XML elsewhere
        raise ValueError(f"aircraft {aircraft!r} is not the name of a model in the aircraft folders")
    package = pathlib.Path(__file__).resolve().parent if package_dir is None else pathlib.Path(package_dir)
    candidates = (package / "data", package.parent)
    for root in candidates:
        if (root / "aircraft" / aircraft / f"{aircraft}.xml").is_file():
            return root
    searched = ", ".join(str(root / "aircraft" / aircraft) for root in candidates)
    raise FileNotFoundError(f"aircraft model {aircraft!r} not found (looked in {searched})")


def rotation_ned_from_body(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """The body->NED rotation for aerospace ZYX Euler angles (rad), row by row as 9 floats
    (plain floats: the per-advance path writes them straight into the truth buffer)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy,
            cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy,
            -sp, sr * cp, cr * cp)


class JSBSimGlider(Plant):
    """The fastrot sailplane in JSBSim.

    `initial` keys (all optional, see INITIAL_DEFAULTS): `altitude_m`, `terrain_elevation_m`,
    `airspeed_mps`, `heading_deg`, `flight_path_deg`, `pitch_deg`, `roll_deg`, `roll_rate_dps`,
    `pitch_rate_dps`, `yaw_rate_dps`, `latitude_deg`, `longitude_deg`. The velocity is set along
    the heading at the flight-path angle; the attitude from roll, pitch and heading, so
    `pitch_deg - flight_path_deg` is the initial angle of attack (wings level). Body axes are the
    model's: x on the zero-lift line of its rolling dive, turned 2.5 deg nose-up from the wing chord
    (aircraft/fastrot_glider/README.md), so a zero-lift dive starts at pitch = flight path.

    `wind` (JSBSim's steady wind; keys WIND_DEFAULTS): `speed_mps` (>= 0, horizontal), `from_deg`
    (the true heading it blows from: 270 is a westerly, blowing east), `down_mps` (downward
    component). The initial airspeed, heading and flight path are then the air-relative velocity's,
    so the glider starts trimmed in the moving air mass and its ground velocity is that plus the
    wind. `turbulence` (JSBSim's FGWinds): `model` "milspec" (default) | "tustin" | "none";
    `severity` "light" | "moderate" | "severe", or MIL-F-8785C's probability-of-exceedance index
    1-7 (TURBULENCE_SEVERITIES); `wind_at_20ft_mps`, by default that of the named intensity (15, 30,
    45 kt), needed for the indices 1, 2, 5 and 7. JSBSim takes the intensity from the index above
    2000 ft and from the wind at 20 ft below 1000 ft (blending in between), on its altitude above
    sea level; the gusts are along the steady wind's direction (north in still air), and include
    rotary gusts (p, q, r) that the model's damping sees. Calm (neither key) leaves JSBSim's
    atmosphere untouched. `seed` seeds JSBSim's turbulence generator (atmosphere/randomseed, which
    takes an int: `seed` modulo 2**31), so the same seed flies the same gusts to the bit, on the
    same build (the normal deviates come from the C++ library's std::normal_distribution).

    `native`: step JSBSim, read the truth and (for the co-simulation loop) set the surface
    commands from C (loop/jsbsim_plant.c), through the jsbsim module's exported C++ members
    FGFDMExec::Run() and SGPropertyNode::getDoubleValue() and setDoubleValue(double), on the C++
    objects its Python objects hold. Their places are this wheel's (Cython's object layout,
    checked on jsbsim 1.3.3), and are checked: the FGFDMExec's pointer is held twice (as FGJSBBase
    and as FGFDMExec), each property node's is the same in two Python objects of one node and
    different for each property, and the truth read from C must be the one read through the
    Python API, to the bit. None (default): natively where all that holds, else in Python; True:
    natively or a RuntimeError; False: in Python. After construction `native` is the C plant in
    use, or None. The co-simulation loop steps a native plant and sets its controls itself
    (fastrot.cosim).
    """

    def __init__(self, initial: dict | None = None, physics_rate_hz: float = 400.0,
                 aircraft: str = "fastrot_glider", native: bool | None = None, wind: dict | None = None,
                 turbulence: dict | None = None, seed: int = 0) -> None:
        super().__init__()
        #: the steady wind NED (m/s), None in still air; the turbulence as JSBSim's (turb-type,
        #: severity index, wind at 20 ft m/s), None when not set
        self.wind_ned = _parse_wind(wind)
        self.turbulence = _parse_turbulence(turbulence)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        state = dict(INITIAL_DEFAULTS)
        for key, value in (initial or {}).items():
            if key not in INITIAL_DEFAULTS:
                raise ValueError(f"unknown initial-state key {key!r}; known: {', '.join(INITIAL_DEFAULTS)}")
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"initial-state {key!r} must be a finite number, got {value!r}")
            state[key] = float(value)
        if not (math.isfinite(physics_rate_hz) and physics_rate_hz > 0):
            raise ValueError(f"physics_rate_hz must be positive, got {physics_rate_hz!r}")
        if state["airspeed_mps"] <= 0:
            raise ValueError(f"airspeed_mps must be positive, got {state['airspeed_mps']}")
        if state["altitude_m"] <= state["terrain_elevation_m"]:
            raise ValueError(f"altitude_m ({state['altitude_m']}) must be above terrain_elevation_m "
                             f"({state['terrain_elevation_m']})")

        self.dt = 1.0 / physics_rate_hz
        self.initial = state
        # JSBSim's (process-wide) debug level: 0 keeps its banner and load report off stdout
        jsbsim.FGJSBBase().debug_lvl = 0
        self.fdm = jsbsim.FGFDMExec(str(find_jsbsim_root(aircraft)))
        self.fdm.disable_output()
        self.fdm.set_dt(self.dt)  # before load_model: filters and delays are discretised at load
        if not self.fdm.load_model(aircraft):
            raise RuntimeError(f"JSBSim could not load aircraft {aircraft!r}")
        self.fdm["simulation/integrator/rate/rotational"] = ADAMS_BASHFORTH_2
        self.fdm["simulation/integrator/position/rotational"] = BUSS_2
        self._set_initial_conditions(state)
        if not self.fdm.run_ic():
            raise RuntimeError("JSBSim rejected the initial conditions")
        self._set_atmosphere(int(seed) % 2**31)
        self._steps = 0
        self._bind_properties()
        self._start_latitude = self.fdm["position/lat-geod-rad"]
        self._start_longitude = self.fdm["position/long-gc-rad"]
        self._start_altitude = self.fdm["position/h-sl-meters"]
        self._radius_north, radius_east = _wgs84_radii(self._start_latitude)
        self._radius_east_scaled = radius_east * math.cos(self._start_latitude)
        self._read_truth()
        self.native = self._bind_native() if native is not False else None
        if native and self.native is None:
            raise RuntimeError("JSBSimGlider: this jsbsim module's C++ objects cannot be stepped from C "
                               f"(jsbsim {jsbsim.__version__}: {self._native_refusal})")

    def _set_initial_conditions(self, state: dict) -> None:
        fdm = self.fdm
        roll = math.radians(state["roll_deg"])
        pitch = math.radians(state["pitch_deg"])
        heading = math.radians(state["heading_deg"])
        path = math.radians(state["flight_path_deg"])
        speed = state["airspeed_mps"]
        velocity_ned = speed * np.array([math.cos(path) * math.cos(heading),
                                         math.cos(path) * math.sin(heading),
                                         -math.sin(path)])
        if self.wind_ned is not None:
            # the ground velocity: the air-relative one carried by the wind
            velocity_ned = velocity_ned + self.wind_ned
            # run_ic hands JSBSim's atmosphere the initial condition's wind (and resets it there),
            # which ic/u-fps ... keep while they set the ground velocity: set it first, so that
            # run_ic's derivatives (which the first Adams-Bashforth step uses) are the windy ones.
            # Its horizontal part only (the initial condition has no vertical setter); the
            # vertical part is JSBSim's gust-down, which run_ic leaves alone.
            north, east, down = self.wind_ned
            fdm["ic/vw-mag-fps"] = math.hypot(north, east) / FEET
            fdm["ic/vw-dir-deg"] = math.degrees(math.atan2(east, north))  # the way it blows
            fdm["atmosphere/gust-down-fps"] = down / FEET
        velocity_body = np.reshape(rotation_ned_from_body(roll, pitch, heading), (3, 3)).T @ velocity_ned
        fdm["ic/lat-geod-deg"] = state["latitude_deg"]
        fdm["ic/long-gc-deg"] = state["longitude_deg"]
        fdm["ic/terrain-elevation-ft"] = state["terrain_elevation_m"] / FEET
        fdm["ic/h-sl-ft"] = state["altitude_m"] / FEET
        fdm["ic/phi-deg"] = state["roll_deg"]
        fdm["ic/theta-deg"] = state["pitch_deg"]
        fdm["ic/psi-true-deg"] = state["heading_deg"]
        fdm["ic/u-fps"] = velocity_body[0] / FEET
        fdm["ic/v-fps"] = velocity_body[1] / FEET
        fdm["ic/w-fps"] = velocity_body[2] / FEET
        fdm["ic/p-rad_sec"] = math.radians(state["roll_rate_dps"])
        fdm["ic/q-rad_sec"] = math.radians(state["pitch_rate_dps"])
        fdm["ic/r-rad_sec"] = math.radians(state["yaw_rate_dps"])

    def _set_atmosphere(self, random_seed: int) -> None:
        """The wind exactly as configured (the initial condition's carries its rounding), and the
        turbulence, after run_ic: its zero time step would make the Tustin filters' coefficients
        infinite. Nothing in calm air, so that a calm flight is the one JSBSim flies by default."""
        fdm = self.fdm
        if self.wind_ned is not None:
            north, east, down = self.wind_ned
            if north or east:
                # the turbulence's axes follow psiw, which JSBSim updates only while the north
                # component is nonzero; setting it rewrites the wind from its magnitude, so first
                fdm["atmosphere/psiw-rad"] = math.atan2(east, north) % (2.0 * math.pi)
            fdm["atmosphere/wind-north-fps"] = north / FEET
            fdm["atmosphere/wind-east-fps"] = east / FEET
            fdm["atmosphere/wind-down-fps"] = 0.0
            fdm["atmosphere/gust-down-fps"] = down / FEET
        if self.turbulence is not None:
            turb_type, severity, wind_at_20ft = self.turbulence
            fdm["atmosphere/randomseed"] = random_seed  # the winds' own generator, from this seed
            fdm["atmosphere/turbulence/milspec/severity"] = severity
            fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = wind_at_20ft / FEET
            fdm["atmosphere/turb-type"] = turb_type

    def _bind_properties(self) -> None:
        """Look every property node up once, and the unit conversions of the truth buffer.

        Per advance, all reads are then one list of bound-method calls, one assignment into
        `Truth.values` and one in-place multiply for the units (the co-simulation calls advance at
        the IMU rate, so this path is most of the plant's cost beyond JSBSim itself).
        """
        manager = self.fdm.get_property_manager()

        def getter(name: str):
            found = manager.get_node(name, False)
            if found is None:
                raise RuntimeError(f"JSBSim property {name!r} does not exist")
            return found.get_double_value

        # the order of _READ_PROPERTIES is the order of the values in _read_truth
        self._getters = [getter(name) for name in _READ_PROPERTIES]
        self._height_ft = getter("position/h-agl-ft")
        self._control_nodes = [manager.get_node(name, False) for name in _CONTROL_PROPERTIES]
        if tuple(name for name, _, _ in TRUTH_LAYOUT) != _TRUTH_ORDER:
            raise RuntimeError("fastrot.plant.TRUTH_LAYOUT changed order; update JSBSimGlider._read_truth")
        # a glider without ballast or fuel: the mass is fixed after loading
        specific_force_scale = FEET / getter("inertia/mass-slugs")()  # lbf/slug = ft/s^2 -> m/s^2
        factors = {"specific_force": specific_force_scale, "velocity_ned": FEET, "height_agl": FEET,
                   "airspeed": FEET}
        self._write_values = struct.Struct(f"{TRUTH_SIZE}d").pack_into  # native float64, as Truth.values
        self._truth_scale = np.ones(TRUTH_SIZE)
        for name, first, shape in TRUTH_LAYOUT:
            self._truth_scale[first:first + int(np.prod(shape))] = factors.get(name, 1.0)

    def _bind_native(self):
        """The C plant (a _JSBSimPlant) on this glider's JSBSim, or None with the reason in
        `_native_refusal`."""
        refusal = _native_layout_refusal(self.fdm)
        if refusal is None:
            nodes, refusal = _node_pointers(self.fdm.get_property_manager(), _READ_PROPERTIES + _CONTROL_PROPERTIES)
        if refusal is not None:
            self._native_refusal = refusal
            return None
        library = _native_library()
        plant = _JSBSimPlant()
        plant.run, plant.getDouble, plant.setDouble = library.jsbsim_run, library.jsbsim_get_double, library.jsbsim_set_double
        plant.fdm = _held_pointer(self.fdm, _FDM_BASICSIZE, _FDM_POINTER_OFFSET)
        plant.nodes[:] = nodes[:len(_READ_PROPERTIES)]
        plant.controlNodes[:] = nodes[len(_READ_PROPERTIES):]
        plant.dt, plant.steps = self.dt, self._steps
        plant.startLatitude, plant.startLongitude = self._start_latitude, self._start_longitude
        plant.startAltitude = self._start_altitude
        plant.radiusNorth, plant.radiusEastScaled = self._radius_north, self._radius_east_scaled
        plant.truthScale[:] = self._truth_scale.tolist()
        plant.feet, plant.maxAirspeed, plant.maxBodyRate = FEET, MAX_AIRSPEED, MAX_BODY_RATE
        plant.status = _STATUS_CODES.index(self.status)
        read = np.empty(TRUTH_SIZE)
        library.fastrot_jsbsim_read_truth(ctypes.byref(plant), read.ctypes.data)
        if not (np.array_equal(read, self.truth.values) and plant.simTime == self.truth.time):
            self._native_refusal = "the truth read from C is not the one read through the Python API"
            return None
        self._advance_native = library.fastrot_jsbsim_advance
        self._set_controls_native = library.fastrot_jsbsim_set_controls
        self._native_pointer = ctypes.addressof(plant)
        self._truth_pointer = self.truth.values.ctypes.data
        return plant

    @property
    def native_arguments(self) -> tuple[int, int, int] | None:
        """For a caller that advances the plant and sets its controls from C (fastrot.cosim): the
        addresses of fastrot_jsbsim_advance, of fastrot_jsbsim_set_controls (for commands within
        [-1, 1]) and of the C plant, or None when the glider flies in Python. After such calls,
        `advance` brings `status` and `truth.time` up to date."""
        if self.native is None:
            return None
        return (*(ctypes.cast(function, ctypes.c_void_p).value
                  for function in (self._advance_native, self._set_controls_native)), self._native_pointer)

    def _read_truth(self) -> None:
        raw = [get() for get in self._getters]
        (p, q, r, p_dot, q_dot, r_dot, force_x, force_y, force_z, v_north, v_east, v_down, latitude,
         longitude, altitude, height_ft, airspeed_fps, alpha, beta, time, roll, pitch, yaw) = raw
        truth = self.truth
        truth.time = time
        values = truth.values
        self._write_values(  # struct packing: a third of the cost of values[:] = (...)
            values, 0,
            # JSBSim's Euler angles come from its quaternion; rebuilding the matrix from them costs
            # a third of get_propagate().get_Tl2b() (which allocates a numpy.matrix per call) and
            # agrees with it to ~1e-8 rad even a hair from the vertical (tests/test_glider.py).
            *rotation_ned_from_body(roll, pitch, yaw),
            p, q, r, p_dot, q_dot, r_dot,
            # non-gravitational force / mass: what an accelerometer at the CG measures
            force_x, force_y, force_z,
            v_north, v_east, v_down,
            # offsets from the start on the local tangent plane (WGS84 radii at the start latitude)
            (latitude - self._start_latitude) * self._radius_north,
            (longitude - self._start_longitude) * self._radius_east_scaled,
            self._start_altitude - altitude,
            latitude, longitude, altitude, height_ft, airspeed_fps, alpha, beta,
        )
        values *= self._truth_scale
        # any NaN or infinity read makes the sum non-finite (the derived values follow from these)
        if (not math.isfinite(sum(raw)) or airspeed_fps * FEET > MAX_AIRSPEED
                or max(abs(p), abs(q), abs(r)) > MAX_BODY_RATE):
            self.status = PlantStatus.DIVERGED
        elif height_ft <= 0.0:
            self.status = PlantStatus.GROUND_IMPACT

    def advance(self, time: float) -> PlantStatus:
        """Run whole physics steps up to `time` (s), update `self.truth`, return the status.

        Stops at the step where the ground is hit or the state diverges; after that it does nothing.
        """
        if self.native is not None:
            self.status = _STATUS_CODES[self._advance_native(self._native_pointer, time, self._truth_pointer)]
            self.truth.time = self.native.simTime
            return self.status
        if self.status is not PlantStatus.RUNNING:
            return self.status
        target_steps = math.floor(time / self.dt + 1e-9)
        steps = self._steps
        if target_steps <= steps:
            return self.status
        run = self.fdm.run
        height_ft = self._height_ft
        while steps < target_steps:
            run()
            steps += 1
            # checked every step so the run ends at the impact, not up to an IMU period later
            if not height_ft() > 0.0:  # also catches NaN
                break
        self._steps = steps
        self._read_truth()
        return self.status

    def set_controls(self, aileron: float, elevator: float, rudder: float) -> None:
        """Surface commands in [-1, 1]; positive elevator is nose up (JSBSim's is nose down)."""
        for name, value in (("aileron", aileron), ("elevator", elevator), ("rudder", rudder)):
            if not (math.isfinite(value) and -1.0 <= value <= 1.0):
                raise ValueError(f"{name} command must be within [-1, 1], got {value!r}")
        self._control_nodes[0].set_double_value(aileron)
        self._control_nodes[1].set_double_value(-elevator)
        self._control_nodes[2].set_double_value(rudder)


def _finite_number(value, key: str) -> float:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)):
        raise ValueError(f"{key} must be a finite number, got {value!r}")
    return float(value)


def _parse_wind(wind: dict | None) -> np.ndarray | None:
    """The `wind` table as the wind's NED velocity (m/s), or None for still air."""
    if wind is None:
        return None
    if not isinstance(wind, dict):
        raise ValueError(f"wind must be a table of {', '.join(WIND_DEFAULTS)}, got {wind!r}")
    values = dict(WIND_DEFAULTS)
    for key, value in wind.items():
        if key not in WIND_DEFAULTS:
            raise ValueError(f"unknown key wind.{key}; known: {', '.join(WIND_DEFAULTS)}")
        values[key] = _finite_number(value, f"wind.{key}")
    if values["speed_mps"] < 0:
        raise ValueError(f"wind.speed_mps must be >= 0 (from_deg gives the direction), got {values['speed_mps']}")
    if values["speed_mps"] == 0 and values["down_mps"] == 0:
        return None
    # blowing from `from_deg` is moving towards the opposite heading
    towards = math.radians(values["from_deg"])
    speed = values["speed_mps"]
    return np.array([-speed * math.cos(towards), -speed * math.sin(towards), values["down_mps"]])


def _parse_turbulence(turbulence: dict | None) -> tuple[int, int, float] | None:
    """The `turbulence` table as JSBSim's (turb-type, severity index, wind at 20 ft m/s), or None."""
    if turbulence is None:
        return None
    if not isinstance(turbulence, dict):
        raise ValueError(f"turbulence must be a table of {', '.join(TURBULENCE_KEYS)}, got {turbulence!r}")
    for key in turbulence:
        if key not in TURBULENCE_KEYS:
            raise ValueError(f"unknown key turbulence.{key}; known: {', '.join(TURBULENCE_KEYS)}")
    model = turbulence.get("model", "milspec")
    if model not in TURBULENCE_MODELS:
        raise ValueError(f"turbulence.model must be one of {', '.join(TURBULENCE_MODELS)}, got {model!r}")
    severity = turbulence.get("severity")
    wind_at_20ft = None
    if "wind_at_20ft_mps" in turbulence:
        wind_at_20ft = _finite_number(turbulence["wind_at_20ft_mps"], "turbulence.wind_at_20ft_mps")
        if wind_at_20ft < 0:
            raise ValueError(f"turbulence.wind_at_20ft_mps must be >= 0, got {wind_at_20ft}")
    if severity is None:
        if model == "none":
            return TURBULENCE_MODELS["none"], 0, 0.0
        raise ValueError(f"turbulence.severity is needed for model {model!r}: "
                         f"{', '.join(TURBULENCE_SEVERITIES)} or an index 1-7")
    named = {index: speed for index, speed in TURBULENCE_SEVERITIES.values()}
    if isinstance(severity, str):
        if severity not in TURBULENCE_SEVERITIES:
            raise ValueError(f"turbulence.severity must be one of {', '.join(TURBULENCE_SEVERITIES)} "
                             f"or an index 1-7, got {severity!r}")
        index = TURBULENCE_SEVERITIES[severity][0]
    elif (not isinstance(severity, bool) and isinstance(severity, (int, float))
          and float(severity).is_integer() and 1 <= severity <= 7):
        index = int(severity)
    else:
        raise ValueError(f"turbulence.severity must be one of {', '.join(TURBULENCE_SEVERITIES)} "
                         f"or an index 1-7, got {severity!r}")
    if wind_at_20ft is None:
        if index not in named:
            raise ValueError(f"turbulence.wind_at_20ft_mps is needed for severity index {index} "
                             "(MIL-F-8785C gives it for light 3, moderate 4 and severe 6 only)")
        wind_at_20ft = named[index]
    return TURBULENCE_MODELS[model], index, wind_at_20ft


def _wgs84_radii(latitude: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature (m) of the WGS84 ellipsoid at `latitude`."""
    semi_major = 6378137.0
    eccentricity_squared = 6.69437999014e-3
    denominator = 1.0 - eccentricity_squared * math.sin(latitude) ** 2
    meridian = semi_major * (1.0 - eccentricity_squared) / denominator**1.5
    prime_vertical = semi_major / math.sqrt(denominator)
    return meridian, prime_vertical


# Where this jsbsim wheel's Python objects hold their C++ pointers (jsbsim/_jsbsim.pyx: Cython lays
# out an object as its PyObject header, 16 bytes, then its C fields, the base class's first).
# FGFDMExec(FGJSBBase): `FGJSBBase *baseptr` at 16, `FGFDMExec *thisptr` at 24, a dict; FGFDMExec
# derives from FGJSBBase alone, so both point to the same object.
_FDM_BASICSIZE, _FDM_BASE_OFFSET, _FDM_POINTER_OFFSET = 40, 16, 24
# FGPropertyNode: a virtual-table pointer (it has C-level methods), then `SGSharedPtr<SGPropertyNode>
# thisptr`, whose one field is the node's address.
_NODE_BASICSIZE, _NODE_POINTER_OFFSET = 32, 24
# the Itanium-mangled names of the three C++ members loop/jsbsim_plant.c calls
_RUN_SYMBOL = "_ZN6JSBSim9FGFDMExec3RunEv"  # bool JSBSim::FGFDMExec::Run()
_GET_DOUBLE_SYMBOL = "_ZNK14SGPropertyNode14getDoubleValueEv"  # double SGPropertyNode::getDoubleValue() const
_SET_DOUBLE_SYMBOL = "_ZN14SGPropertyNode14setDoubleValueEd"  # bool SGPropertyNode::setDoubleValue(double)
_SYMBOLS = (_RUN_SYMBOL, _GET_DOUBLE_SYMBOL, _SET_DOUBLE_SYMBOL)


class _JSBSimPlant(ctypes.Structure):
    """loop/jsbsim_plant.c's JSBSimPlant, field by field (checked against its size when loaded)."""

    _fields_ = [("run", ctypes.c_void_p), ("getDouble", ctypes.c_void_p), ("setDouble", ctypes.c_void_p),
                ("fdm", ctypes.c_void_p), ("nodes", ctypes.c_void_p * len(_READ_PROPERTIES)),
                ("controlNodes", ctypes.c_void_p * len(_CONTROL_PROPERTIES)), ("dt", ctypes.c_double),
                ("steps", ctypes.c_int64), ("status", ctypes.c_int64),
                ("startLatitude", ctypes.c_double), ("startLongitude", ctypes.c_double),
                ("startAltitude", ctypes.c_double), ("radiusNorth", ctypes.c_double),
                ("radiusEastScaled", ctypes.c_double), ("truthScale", ctypes.c_double * TRUTH_SIZE),
                ("feet", ctypes.c_double), ("maxAirspeed", ctypes.c_double), ("maxBodyRate", ctypes.c_double),
                ("simTime", ctypes.c_double)]


def _held_pointer(wrapper, basicsize: int, offset: int) -> int | None:
    """The pointer a jsbsim Python object holds at `offset`, if its type has the expected size."""
    if type(wrapper).__basicsize__ != basicsize:
        return None
    return ctypes.c_void_p.from_address(id(wrapper) + offset).value


def _native_layout_refusal(fdm) -> str | None:
    """Why JSBSim cannot be stepped from C through this module, or None."""
    module = ctypes.CDLL(jsbsim._jsbsim.__file__)
    if not all(hasattr(module, symbol) for symbol in _SYMBOLS):
        return "the module does not export FGFDMExec::Run and SGPropertyNode::getDoubleValue and setDoubleValue"
    pointer = _held_pointer(fdm, _FDM_BASICSIZE, _FDM_POINTER_OFFSET)
    if not pointer or pointer != _held_pointer(fdm, _FDM_BASICSIZE, _FDM_BASE_OFFSET):
        return f"no FGFDMExec pointer where expected in {type(fdm).__name__}"
    return None


def _node_pointers(manager, names) -> tuple[list[int] | None, str | None]:
    """The SGPropertyNode addresses of the properties `names`, or None and why they cannot be had."""
    nodes = []
    for name in names:
        first, second = manager.get_node(name, False), manager.get_node(name, False)
        pointer = _held_pointer(first, _NODE_BASICSIZE, _NODE_POINTER_OFFSET)
        if pointer is None or pointer != _held_pointer(second, _NODE_BASICSIZE, _NODE_POINTER_OFFSET):
            return None, f"no property node pointer where expected in {type(first).__name__}"
        nodes.append(pointer)
    if len(set(nodes)) != len(nodes):  # one pointer per property, or it is not a node's
        return None, "property nodes of different names share a pointer"
    return nodes, None


@functools.cache
def _native_library():
    """loop/jsbsim_plant.c, with the jsbsim module's three members (as `jsbsim_run`,
    `jsbsim_get_double` and `jsbsim_set_double`)."""
    from fastrot.fmu import loop_library

    library = loop_library()
    library.fastrot_jsbsim_plant_size.restype = ctypes.c_size_t
    if library.fastrot_jsbsim_plant_size() != ctypes.sizeof(_JSBSimPlant):
        raise RuntimeError("fastrot.glider._JSBSimPlant no longer matches loop/jsbsim_plant.c's JSBSimPlant")
    library.fastrot_jsbsim_read_truth.argtypes = (ctypes.c_void_p, ctypes.c_void_p)
    library.fastrot_jsbsim_read_truth.restype = None
    library.fastrot_jsbsim_advance.argtypes = (ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p)
    library.fastrot_jsbsim_advance.restype = ctypes.c_int
    library.fastrot_jsbsim_set_controls.argtypes = (ctypes.c_void_p, ctypes.c_void_p)
    library.fastrot_jsbsim_set_controls.restype = None
    module = ctypes.CDLL(jsbsim._jsbsim.__file__)
    library.jsbsim_run, library.jsbsim_get_double, library.jsbsim_set_double = (
        ctypes.cast(getattr(module, symbol), ctypes.c_void_p).value for symbol in _SYMBOLS)
    return library
