"""The DcmEstimator FMU's variable table: the single source of its interface.

Both modelDescription.xml files (FMI 2.0 and FMI 3.0) and the C value-reference table the glue
reads (fmu_variables.h) are generated from VARIABLES by generate.py, so the two FMI versions and
the binary can never disagree about a name, a value reference, a type, a unit, a start value or a
range. Value references are the positions in VARIABLES; names follow docs/conventions.md
(structured names with 1-based indices, camelCase parameters). Each entry also names the field of
the estimator core's struct (estimator/dcm_estimator.h) it maps onto: inputs onto DcmInputs,
parameters onto DcmParams, outputs onto DcmOutputs, the time onto the FMU's own clock.

This module is plain data with no imports from the package, so the build can load it from the
source tree or from an installed wheel alike.
"""

import math
from dataclasses import dataclass

DEG = math.pi / 180.0
STANDARD_GRAVITY = 9.80665  # m/s^2

# Unit name -> (SI base-unit exponents, factor). The factor maps a value in the unit onto SI.
UNITS = {
    "1": ({}, 1.0),
    "rad": ({"rad": 1}, 1.0),
    "rad/s": ({"rad": 1, "s": -1}, 1.0),
    "1/s": ({"s": -1}, 1.0),
    "1/s2": ({"s": -2}, 1.0),
    "s": ({"s": 1}, 1.0),
    "m/s": ({"m": 1, "s": -1}, 1.0),
    "m/s2": ({"m": 1, "s": -2}, 1.0),
    # Tesla = kg A^-1 s^-2. The estimator uses only the field's direction; uT is what files carry.
    "uT": ({"kg": 1, "A": -1, "s": -2}, 1e-6),
}

# C storage of each core field, so the glue reads and writes it with the right width.
C_DOUBLE, C_INT, C_INT32 = "double", "int", "int32_t"


@dataclass(frozen=True)
class Variable:
    name: str  # FMI name
    type: str  # "Real" | "Integer" | "Boolean" (FMI 2 spelling; FMI 3 maps it)
    causality: str  # "independent" | "input" | "parameter" | "output"
    c_field: str  # member of DcmInputs / DcmParams / DcmOutputs (ModelData for the time)
    c_index: int | None  # element of an array member (row-major for dcm), None for a scalar
    c_storage: str  # C_DOUBLE | C_INT | C_INT32
    description: str
    unit: str | None = None  # Real only
    start: float | int | bool | None = None  # inputs and parameters
    minimum: float | int | None = None  # parameters only
    maximum: float | int | None = None


def _vector(name, count, causality, description, unit, start=None):
    """Real array variables name[1..count] onto the core's array member `name`."""
    starts = start if start is not None else [None] * count
    return [
        Variable(f"{name}[{i + 1}]", "Real", causality, name, i, C_DOUBLE,
                 f"{description}, element {i + 1}", unit, starts[i])
        for i in range(count)
    ]


def _real_parameter(name, unit, start, minimum, maximum, description):
    return Variable(name, "Real", "parameter", name, None, C_DOUBLE, description, unit, start,
                    minimum, maximum)


def _switch(name, description):
    """A Boolean parameter switching one fast-rotation extension; every extension defaults on."""
    return Variable(name, "Boolean", "parameter", name, None, C_INT, description, start=True)


def _switch_off(name, description):
    """A Boolean parameter switching an extension that is measured but not on by default."""
    return Variable(name, "Boolean", "parameter", name, None, C_INT, description, start=False)


def _real_output(name, unit, description):
    return Variable(name, "Real", "output", name, None, C_DOUBLE, description, unit)


def _boolean_output(name, description):
    return Variable(name, "Boolean", "output", name, None, C_INT, description)


# FMI 3 requires an independent variable; FMI 2 gets the same one so the two tables stay identical.
_TIME = Variable("time", "Real", "independent", "time", None, C_DOUBLE,
                 "Simulation time (start time plus the sum of the steps)", "s")

_INPUTS = [
    *_vector("gyro", 3, "input", "Body angular rate (FRD)", "rad/s", [0.0, 0.0, 0.0]),
    *_vector("accel", 3, "input", "Specific force in body axes (level and still reads (0, 0, -g))",
             "m/s2", [0.0, 0.0, -STANDARD_GRAVITY]),
    *_vector("mag", 3, "input", "Magnetic field in body axes (any unit; only its direction is used; "
             "zero means no magnetometer)", "uT", [0.0, 0.0, 0.0]),
    Variable("airspeed", "Real", "input", "airspeed", None, C_DOUBLE,
             "Airspeed for the centripetal compensation omega x (V, 0, 0) of the accelerometer (0 = none)",
             "m/s", 0.0),
    *_vector("gpsVelocity", 3, "input", "Velocity over the ground of the latest GPS fix, NED", "m/s",
             [0.0, 0.0, 0.0]),
    Variable("magCount", "Integer", "input", "magCount", None, C_INT32,
             "Magnetometer sample counter: a sample is fused each time it changes", start=0),
    Variable("gpsCount", "Integer", "input", "gpsCount", None, C_INT32,
             "GPS fixes delivered so far (0: none): a fix is used each time it changes", start=0),
]

_PARAMETERS = [
    _real_parameter("kpRollPitch", "1/s", 0.15, 0.0, 100.0,
                    "Proportional gain on the roll-pitch error e_rp = d_meas x d_est"),
    _real_parameter("kiRollPitch", "1/s2", 0.0087, 0.0, 100.0,
                    "Integral gain on the roll-pitch error"),
    _real_parameter("kpYaw", "1/s", 0.15, 0.0, 100.0,
                    "Proportional gain on the magnetometer heading error (applied about the earth vertical)"),
    _real_parameter("kiYaw", "1/s2", 0.0087, 0.0, 100.0, "Integral gain on the heading error"),
    _switch("dizzyProof", "Freeze the drift integrators while the spin rate exceeds spinRateLimit"),
    _real_parameter("spinRateLimit", "rad/s", 20.0 * DEG, 0.0, 100.0,
                    "Spin rate above which the integrators freeze (MatrixPilot and ArduPilot: 20 deg/s)"),
    _switch("variableGain", "Boost the proportional gains with the spin rate"),
    _real_parameter("gainBoostStart", "rad/s", 50.0 * DEG, 1e-3, 100.0,
                    "Spin rate where the boost starts: boost = clamp(rate/start, 1, end/start)"),
    _real_parameter("gainBoostEnd", "rad/s", 500.0 * DEG, 1e-3, 100.0,
                    "Spin rate where the boost stops growing"),
    _switch("gyroCalibration", "Calibrate the gyro gains in flight (seed Equation 7); from the magnetometer's "
            "feedback alone while the accelerometer's down vectors scatter over a revolution"),
    _real_parameter("gyroCalibrationTau", "s", 10.0, 1e-3, 1e6,
                    "Time constant of the gain calibration (the longest: see gyroCalibrationBoost)"),
    _switch("gyroCalibrationBoost",
            "Raise the calibration rate with the gain boost, up to the rate at which the calibration and the "
            "proportional loop it reads are critically damped (boost * min(kpRollPitch, kpYaw) / 4), never "
            "below 1 / gyroCalibrationTau (fastrot's addition, not in the seed)"),
    _switch("gyroCalibrationAxial",
            "Read Eq. 7's gain errors from the feedback along the rotation axis only, where the attitude "
            "error's rotation adds nothing, and spread them as a least-squares step that remembers which "
            "combinations of gains earlier rotations measured; off: the seed's n_i P_i per axis "
            "(fastrot's addition, not in the seed)"),
    _switch_off("gyroCalibrationCrossAxis",
            "Calibrate the whole gyro sensitivity matrix: besides the gains, its cross-axis terms, read from the "
            "feedback across the rotation axis, where the loop holds the error of the column the rotation "
            "excites as a standing attitude error; a least-squares step with memory, shared with "
            "accelOffsetEstimation; with gyroCalibrationAxial only (fastrot's addition, not in the seed)"),
    _switch_off("accelOffsetEstimation",
            "Estimate a body-fixed accelerometer offset (the power-up tilt), which turns with the aircraft and "
            "so shows across the rotation axis in a rotation, and take it off every accelerometer sample "
            "(fastrot's addition, not in the seed)"),
    _real_parameter("gyroCalibrationMinRate", "rad/s", 50.0 * DEG, 0.0, 100.0,
                    "Spin rate above which the gains are calibrated"),
    _real_parameter("gyroGainLimit", "1", 0.1, 0.0, 0.5,
                    "Calibrated gains stay within 1 +/- this limit"),
    Variable("rotationUpdate", "Integer", "parameter", "rotationUpdate", None, C_INT,
             "Rotation update: 0 first-order I + [theta x], 1 boosted theta (1 + |theta|^2/3), "
             "2 exact exponential map", start=2, minimum=0, maximum=2),
    _switch("magLatencyCompensation",
            "Rotate each magnetometer sample with the attitude at the instant it was measured"),
    _real_parameter("magLatency", "s", 0.085, 0.0, 1.0,
                    "Magnetometer latency (MatrixPilot's HMC5843: 0.085 s)"),
    _real_parameter("magDeclination", "rad", 0.0, -math.pi, math.pi,
                    "Magnetic declination, east positive"),
    _real_parameter("forwardAccelerationTau", "s", 0.35, 0.0, 10.0,
                    "Time constant of the observer that takes the forward acceleration (removed from the "
                    "accelerometer) from the accelerometer's own x reading and corrects it slowly with the "
                    "airspeed (MatrixPilot differentiates the GPS speed); 0: none"),
    _switch("magLevelFromAccel",
            "Level each magnetometer sample with the accelerometer's down vector (averaged since the previous "
            "sample) instead of the estimate's own tilt, so that a tilt error does not read as tan(dip) times "
            "as much heading error (fastrot's addition, not in the seed)"),
    _switch("gpsAiding",
            "While the accelerometer's down vectors scatter over a revolution (a spin, where the centripetal "
            "model omega x (V, 0, 0) is far off) and GPS fixes arrive, take the roll-pitch reference from the GPS "
            "velocity's change against the accelerometer integrated in estimated earth axes (fastrot's "
            "addition, not in the seed)"),
    _real_parameter("gpsLatency", "s", 0.1, 0.0, 1.0,
                    "Age of a GPS fix when it is handed over (an estimate for a u-blox receiver)"),
    _real_parameter("gpsWindow", "s", 0.5, 0.0, 10.0,
                    "Shortest time between the two GPS fixes one roll-pitch reference is formed from"),
]

_DCM = [
    Variable(f"dcm[{row + 1},{column + 1}]", "Real", "output", "dcm", 3 * row + column, C_DOUBLE,
             f"Direction cosine matrix R (body to NED), row {row + 1}, column {column + 1}", "1")
    for row in range(3) for column in range(3)
]

_OUTPUTS = [
    *_vector("q", 4, "output", "Attitude quaternion (w, x, y, z), w >= 0, body to NED", "1"),
    *_vector("euler", 3, "output", "Euler angles roll, pitch, yaw (aerospace ZYX)", "rad"),
    *_DCM,
    *_vector("gyroGain", 3, "output", "Gain applied to the raw gyro reading", "1"),
    *[Variable(f"gyroCorrection[{row + 1},{column + 1}]", "Real", "output", "gyroCorrection", 3 * row + column,
               C_DOUBLE, f"Matrix applied to the raw gyro (calibrated: the inverse of its sensitivity matrix), "
               f"row {row + 1}, column {column + 1}; its diagonal is gyroGain", "1")
      for row in range(3) for column in range(3)],
    *_vector("accelOffset", 3, "output", "Estimated body-fixed accelerometer offset taken off each sample",
             "m/s2"),
    *_vector("gyroDrift", 3, "output", "Integral feedback term omega_I", "rad/s"),
    *_vector("feedback", 3, "output", "Proportional feedback term omega_P", "rad/s"),
    _real_output("spinRate", "rad/s", "Magnitude of the gain-corrected gyro rate, without feedback"),
    _real_output("gainBoost", "1", "Multiplier on the proportional gains in use"),
    _real_output("errorRollPitch", "rad", "Magnitude of the roll-pitch error e_rp"),
    _real_output("errorYaw", "rad", "Magnitude of the heading error e_yaw"),
    _boolean_output("integratorsFrozen", "The dizzy-proof integrator freeze is active (or its hold of 1/kp after a fast rotation)"),
    _boolean_output("calibrating", "The gyro gains are being updated"),
    Variable("rejectedSamples", "Integer", "output", "rejectedSamples", None, C_INT32,
             "Number of samples rejected as non-finite or implausible"),
]

VARIABLES = [_TIME, *_INPUTS, *_PARAMETERS, *_OUTPUTS]

MODEL_IDENTIFIER = "DcmEstimator"
DEFAULT_STEP_SIZE = 0.005  # s: the 200 Hz IMU rate of later MatrixPilot boards
