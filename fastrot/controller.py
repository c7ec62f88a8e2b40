"""MatrixPilot-style stabilization and dive/spin recovery, flown on an attitude estimate.

`Controller.update(time_s, mode, dcm, body_rate, airspeed, stick)` returns the surface commands
(aileron, elevator, rudder) in [-1, 1], signs as in fastrot/plant.py: +aileron rolls right,
+elevator pitches the nose up, +rudder yaws the nose right. `dcm` is body (FRD) -> earth (NED),
`body_rate` the gyro (rad/s), `airspeed` m/s; the co-simulation passes the *estimated* DCM (or the
truth, for the truth-flown reference), so whatever the estimator gets wrong, the controller flies.
The laws run in C (controller/stabilization.c, which follows this description line by line); this
module holds their configuration, checks it and calls them. The co-simulation loop calls them from
C at its controller ticks, on the same state.

Modes
- "manual": the stick goes straight to the surfaces (the scenario's open-loop manoeuvre).
- "stabilize": MatrixPilot's roll and pitch stabilization (MatrixPilot options.h: ROLLKP/ROLLKD,
  PITCHGAIN/PITCHKD, ROLL_ELEV_MIX, YAWKD_RUDDER): aileron from the bank error with roll-rate damping
  from the gyro, elevator from the pitch error with pitch-rate damping plus extra up-elevator in a
  bank, rudder from the stick with yaw-rate damping. MatrixPilot's roll term is rmat[6], the sine of
  the bank for a level nose; this controller uses the bank angle itself, atan2(R32, R33), the same
  near wings level but growing instead of fading out towards 180 deg, which an inverted exit from
  a roll needs. The stick commands bank (aileron) and a pitch offset (elevator) — a
  stabilized RC plane's "attitude mode" — while the rudder stick adds to the yaw damper.
- "recover": what a pilot does at the end of a dive or spin, in stages chosen from the measured
  state every tick (not on a timetable):
    1. stop_rotation — while the roll-and-yaw rate exceeds `recover_stop_rate_dps`: aileron and
       rudder against the measured roll and yaw rates, the wing unloaded (pitch rate to zero);
    2. level_wings — roll to wings level with rate damping, still unloaded (pulling in a steep bank
       only tightens a spiral);
    3. pull_out — once the bank is within `recover_pull_bank_deg`: raise the nose towards
       `recover_pitch_deg` with a pitch-rate command capped so that the load factor stays at or
       below `max_load_factor` (the cap holds in every stage: at dive speed the glider pulls g's
       with the elevator neutral);
    4. recovered — once the wings are level (|bank| < `recovered_bank_deg`), the rates small
       (< `recovered_rate_dps`) and the nose at or above `recovered_pitch_deg`: `recovered_time`
       is set and the controller holds wings level and `pitch_trim_deg`.
  The stages move forward only, except pull_out -> level_wings when the bank grows past twice
  `recover_pull_bank_deg`. Entering "recover" from another mode starts a new recovery (stage 1,
  `recovered_time` None); leaving it keeps `recovered_time` for whoever measures the run. The
  stick is ignored while recovering: the recovery is the pilot's command.

Gains are given at `reference_airspeed` and scaled by reference/airspeed (clamped): the roll or
pitch rate that one unit of surface produces grows in proportion to airspeed (pb/2V is set by the
surface deflection), so a rate-and-angle loop keeps its bandwidth when its gains scale with 1/V.
"""

from __future__ import annotations

import ctypes
import functools
import math

import numpy as np

MODES = ("manual", "stabilize", "recover")

#: the recovery's stages, in the order a recovery normally passes through them
RECOVERY_STAGES = ("stop_rotation", "level_wings", "pull_out", "recovered")

#: every configuration key, its default and what it means (units in the name where they are not SI).
#: The defaults were tuned on aircraft/fastrot_glider with the controller at 40 Hz.
DEFAULT_CONFIG: dict[str, float] = {
    # roll: aileron per rad of bank error and per rad/s of roll rate, at the reference airspeed
    "roll_kp": 1.0,
    "roll_kd": 0.12,
    # pitch: elevator per rad of pitch error and per rad/s of pitch rate
    "pitch_kp": 1.0,
    "pitch_kd": 0.2,
    # rudder per rad/s of yaw rate (yaw damper)
    "yaw_kd": 0.1,
    # extra up-elevator per unit of (1/cos(bank) - 1): the lift a level turn needs (ROLL_ELEV_MIX)
    "turn_elevator_mix": 0.1,
    # elevator that trims the glide with the stick centred
    "elevator_trim": 0.0,
    # pitch held with the stick centred, and the bank and pitch offset a full stick commands
    "pitch_trim_deg": 0.0,
    "max_bank_deg": 45.0,
    "max_pitch_offset_deg": 20.0,
    # gain scheduling: gains as given at reference_airspeed, scaled by reference/airspeed within limits
    "reference_airspeed": 20.0,
    "min_gain_scale": 0.3,
    "max_gain_scale": 2.0,
    # recovery, stage 1: roll-and-yaw rate above which the rotation is stopped first (with the roll
    # damper's aileron), and the rudder per rad/s of yaw rate used to stop it (large: full opposite
    # rudder is the standard spin recovery)
    "recover_stop_rate_dps": 60.0,
    "recover_yaw_kd": 1.0,
    # recovery, stages 2-3: bank within which the pull-out starts; the pitch the pull-out aims for;
    # the pitch-rate command per rad of pitch error; the load-factor limit; the elevator per rad/s
    # of pitch-rate error and its integral gain (1/s) that trims the elevator for the dive speed
    "recover_pull_bank_deg": 45.0,
    "recover_pitch_deg": 5.0,
    "recover_pitch_rate_gain": 3.0,
    "max_load_factor": 4.0,
    "recover_q_kp": 0.5,
    "recover_q_ki": 2.0,
    # when the recovery counts as done
    "recovered_bank_deg": 10.0,
    "recovered_rate_dps": 30.0,
    "recovered_pitch_deg": 0.0,
}

#: keys that may be negative (the others are gains, limits or speeds and must be >= 0)
SIGNED_KEYS = {"elevator_trim", "pitch_trim_deg", "recover_pitch_deg", "recovered_pitch_deg"}


def validate_config(config: dict | None) -> dict[str, float]:
    """The defaults updated with `config`; unknown keys, non-numbers and bad ranges -> ValueError."""
    merged = dict(DEFAULT_CONFIG)
    if config is None:
        return merged
    if not isinstance(config, dict):
        raise ValueError(f"controller config must be a table (dict), got {type(config).__name__}")
    unknown = sorted(set(config) - set(DEFAULT_CONFIG))
    if unknown:
        raise ValueError(
            f"unknown controller key(s) {', '.join(map(repr, unknown))}; known keys: {', '.join(DEFAULT_CONFIG)}"
        )
    for key, value in config.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"controller key {key!r} must be a finite number, got {value!r}")
        if value < 0 and key not in SIGNED_KEYS:
            raise ValueError(f"controller key {key!r} must be >= 0, got {value!r}")
        merged[key] = float(value)
    if merged["reference_airspeed"] <= 0:
        raise ValueError(f"controller key 'reference_airspeed' must be > 0, got {merged['reference_airspeed']!r}")
    if merged["min_gain_scale"] > merged["max_gain_scale"]:
        raise ValueError(
            f"controller key 'min_gain_scale' ({merged['min_gain_scale']}) exceeds 'max_gain_scale' "
            f"({merged['max_gain_scale']})"
        )
    if merged["max_load_factor"] <= 1.0:
        raise ValueError(f"controller key 'max_load_factor' must exceed 1 g, got {merged['max_load_factor']!r}")
    return merged


class _ControllerConfig(ctypes.Structure):
    """controller/stabilization.c's ControllerConfig: DEFAULT_CONFIG's keys in its order, angles
    in radians."""

    _fields_ = [(name, ctypes.c_double) for name in (
        "rollKp", "rollKd", "pitchKp", "pitchKd", "yawKd", "turnElevatorMix", "elevatorTrim",
        "pitchTrim", "maxBank", "maxPitchOffset", "referenceAirspeed", "minGainScale", "maxGainScale",
        "stopRate", "recoverYawKd", "pullBank", "recoverPitch", "recoverPitchRateGain", "maxLoadFactor",
        "recoverQKp", "recoverQKi", "recoveredBank", "recoveredRate", "recoveredPitch")]


class _ControllerState(ctypes.Structure):
    """controller/stabilization.c's Controller, field by field (checked against its size when loaded)."""

    _fields_ = [("config", _ControllerConfig), ("mode", ctypes.c_int64), ("stage", ctypes.c_int64),
                ("recovered", ctypes.c_int64), ("recoveredTime", ctypes.c_double), ("updated", ctypes.c_int64),
                ("lastTime", ctypes.c_double), ("pitchRateIntegral", ctypes.c_double),
                ("lastElevator", ctypes.c_double)]


@functools.cache
def _library() -> ctypes.CDLL:
    from fastrot.fmu import build_controller_library

    library = ctypes.CDLL(str(build_controller_library()))
    library.fastrot_controller_size.restype = ctypes.c_int64
    if library.fastrot_controller_size() != ctypes.sizeof(_ControllerState):
        raise RuntimeError("fastrot.controller._ControllerState no longer matches controller/stabilization.c's Controller")
    library.fastrot_controller_update.restype = ctypes.c_int
    library.fastrot_controller_update.argtypes = (
        ctypes.c_void_p, ctypes.c_double, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
        ctypes.c_void_p, ctypes.c_void_p)
    return library


#: the C configuration field of each key; keys ending in _deg or _dps are given to C in radians
_CONFIG_FIELDS = dict(zip(DEFAULT_CONFIG, (name for name, _ in _ControllerConfig._fields_), strict=True))


class Controller:
    """Stabilization and recovery on a (possibly estimated) DCM; see the module docstring. The laws
    run in C (controller/stabilization.c), on the state this object holds: the co-simulation loop
    calls them itself at its controller ticks (`update_arguments`)."""

    def __init__(self, config: dict | None = None) -> None:
        self.config = validate_config(config)
        self._library = _library()
        self._state = _ControllerState()
        for key, value in self.config.items():
            radians = key.endswith(("_deg", "_dps"))
            setattr(self._state.config, _CONFIG_FIELDS[key], math.radians(value) if radians else value)
        self._state.mode = -1
        self._state.stage = -1
        self._state.lastElevator = self.config["elevator_trim"]
        self._pointer = ctypes.addressof(self._state)
        self._commands = np.zeros(3)
        self._stick = np.zeros(3)

    @property
    def recovered_time(self) -> float | None:
        """When the current recovery reached wings level, pulled out (s); None until then."""
        return self._state.recoveredTime if self._state.recovered else None

    @property
    def recovery_stage(self) -> str | None:
        """The recovery stage of the last update (one of RECOVERY_STAGES), None outside "recover"."""
        return None if self._state.stage < 0 else RECOVERY_STAGES[self._state.stage]

    @property
    def update_arguments(self) -> tuple[int, int, int]:
        """For a caller that updates the controller from C (fastrot.cosim): the addresses of
        fastrot_controller_update, of this controller's state and of its `recovered` flag."""
        function = ctypes.cast(self._library.fastrot_controller_update, ctypes.c_void_p).value
        return function, self._pointer, self._pointer + _ControllerState.recovered.offset

    def update(
        self,
        time_s: float,
        mode: str,
        dcm: np.ndarray,
        body_rate: np.ndarray,
        airspeed: float,
        stick: tuple[float, float, float],
    ) -> tuple[float, float, float]:
        """Surface commands (aileron, elevator, rudder) in [-1, 1] for this controller tick."""
        if mode not in MODES:
            raise ValueError(f"controller mode must be one of {MODES}, got {mode!r}")
        if np.shape(dcm) != (3, 3) or np.shape(body_rate) != (3,) or len(stick) != 3:
            raise ValueError(
                f"controller needs a 3x3 dcm, 3 body rates and 3 stick values; got shapes "
                f"{np.shape(dcm)}, {np.shape(body_rate)}, {len(stick)}"
            )
        dcm = np.ascontiguousarray(dcm, dtype=np.float64)
        body_rate = np.ascontiguousarray(body_rate, dtype=np.float64)
        self._stick[:] = stick
        if self._library.fastrot_controller_update(
            self._pointer, float(time_s), MODES.index(mode), dcm.ctypes.data, body_rate.ctypes.data,
            float(airspeed), self._stick.ctypes.data, self._commands.ctypes.data,
        ):
            raise ValueError(f"controller time went backwards: {time_s} s after {self._state.lastTime} s")
        aileron, elevator, rudder = self._commands.tolist()
        return aileron, elevator, rudder
