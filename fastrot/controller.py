"""MatrixPilot-style stabilization and dive/spin recovery, flown on an attitude estimate.

`Controller.update(time_s, mode, dcm, body_rate, airspeed, stick)` returns the surface commands
(aileron, elevator, rudder) in [-1, 1], signs as in fastrot/plant.py: +aileron rolls right,
+elevator pitches the nose up, +rudder yaws the nose right. `dcm` is body (FRD) -> earth (NED),
`body_rate` the gyro (rad/s), `airspeed` m/s; the co-simulation passes the *estimated* DCM (or the
truth, for the truth-flown reference), so whatever the estimator gets wrong, the controller flies.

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

import math

import numpy as np

STANDARD_GRAVITY = 9.80665  # m/s^2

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


def clip_unit(value: float) -> float:
    return -1.0 if value < -1.0 else 1.0 if value > 1.0 else value


def wrap_pi(angle: float) -> float:
    return math.remainder(angle, 2.0 * math.pi)


class Controller:
    """Stabilization and recovery on a (possibly estimated) DCM; see the module docstring."""

    def __init__(self, config: dict | None = None) -> None:
        self.config = validate_config(config)
        c = self.config
        # angles to radians once, so update() does plain arithmetic
        self._pitch_trim = math.radians(c["pitch_trim_deg"])
        self._max_bank = math.radians(c["max_bank_deg"])
        self._max_pitch_offset = math.radians(c["max_pitch_offset_deg"])
        self._stop_rate = math.radians(c["recover_stop_rate_dps"])
        self._pull_bank = math.radians(c["recover_pull_bank_deg"])
        self._recover_pitch = math.radians(c["recover_pitch_deg"])
        self._recovered_bank = math.radians(c["recovered_bank_deg"])
        self._recovered_rate = math.radians(c["recovered_rate_dps"])
        self._recovered_pitch = math.radians(c["recovered_pitch_deg"])
        #: when the current recovery reached wings level, pulled out (s); None until then
        self.recovered_time: float | None = None
        #: the recovery stage of the last update (one of RECOVERY_STAGES), None outside "recover"
        self.recovery_stage: str | None = None
        self._mode: str | None = None
        self._last_time: float | None = None
        self._pitch_rate_integral = 0.0
        self._last_elevator = self.config["elevator_trim"]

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
        dt = 0.0 if self._last_time is None else time_s - self._last_time
        if dt < 0.0:
            raise ValueError(f"controller time went backwards: {time_s} s after {self._last_time} s")
        self._last_time = time_s
        entering = mode != self._mode
        self._mode = mode

        commands = self._commands(mode, entering, time_s, dt, dcm, body_rate, airspeed, stick)
        self._last_elevator = commands[1]
        return commands

    def _commands(self, mode, entering, time_s, dt, dcm, body_rate, airspeed, stick) -> tuple[float, float, float]:
        if mode == "manual":
            self.recovery_stage = None
            return clip_unit(float(stick[0])), clip_unit(float(stick[1])), clip_unit(float(stick[2]))

        bank = math.atan2(dcm[2][1], dcm[2][2])
        pitch = -math.asin(max(-1.0, min(1.0, dcm[2][0])))
        roll_rate, pitch_rate, yaw_rate = float(body_rate[0]), float(body_rate[1]), float(body_rate[2])
        scale = self._gain_scale(airspeed)

        if mode == "stabilize":
            self.recovery_stage = None
            return self._stabilize(
                bank, pitch, roll_rate, pitch_rate, yaw_rate, scale,
                target_bank=float(stick[0]) * self._max_bank,
                target_pitch=self._pitch_trim + float(stick[1]) * self._max_pitch_offset,
                rudder_stick=float(stick[2]),
            )

        if entering:
            self.recovered_time = None
            self.recovery_stage = RECOVERY_STAGES[0]
            # The pitch-rate loop starts from the elevator flown until now, or from the trim if that
            # was further up: "neutral or forward stick" while the rotation is stopped, as below.
            # From a zero-lift dive the step to the glide trim would itself be a 3 g pull while the
            # roll is still being stopped; from a spin's full up elevator the trim unstalls the wing.
            trim = self.config["elevator_trim"]
            self._pitch_rate_integral = (min(self._last_elevator, trim) - trim) / scale
        return self._recover(time_s, dt, bank, pitch, roll_rate, pitch_rate, yaw_rate, scale, airspeed)

    # ------------------------------------------------------------------------------------------

    def _gain_scale(self, airspeed: float) -> float:
        c = self.config
        if not airspeed > 0.0:  # also catches NaN: no airspeed -> the most authority allowed
            return c["max_gain_scale"]
        return min(c["max_gain_scale"], max(c["min_gain_scale"], c["reference_airspeed"] / airspeed))

    def _roll_to(self, target_bank: float, bank: float, roll_rate: float, scale: float) -> float:
        c = self.config
        return scale * (c["roll_kp"] * wrap_pi(target_bank - bank) - c["roll_kd"] * roll_rate)

    def _stabilize(
        self,
        bank: float,
        pitch: float,
        roll_rate: float,
        pitch_rate: float,
        yaw_rate: float,
        scale: float,
        target_bank: float,
        target_pitch: float,
        rudder_stick: float,
    ) -> tuple[float, float, float]:
        c = self.config
        aileron = self._roll_to(target_bank, bank, roll_rate, scale)
        # a banked wing needs 1/cos(bank) of the lift to hold height; capped beyond 60 deg of bank
        turn_lift = min(1.0, 1.0 / max(0.5, abs(math.cos(bank))) - 1.0)
        elevator = (
            c["elevator_trim"]
            + scale * (c["pitch_kp"] * (target_pitch - pitch) - c["pitch_kd"] * pitch_rate)
            + c["turn_elevator_mix"] * turn_lift
        )
        rudder = rudder_stick - scale * c["yaw_kd"] * yaw_rate
        return clip_unit(aileron), clip_unit(elevator), clip_unit(rudder)

    def _recover(
        self,
        time_s: float,
        dt: float,
        bank: float,
        pitch: float,
        roll_rate: float,
        pitch_rate: float,
        yaw_rate: float,
        scale: float,
        airspeed: float,
    ) -> tuple[float, float, float]:
        c = self.config
        rate = math.sqrt(roll_rate * roll_rate + pitch_rate * pitch_rate + yaw_rate * yaw_rate)
        # the pull-out itself is a pitch rate, so "still rotating" looks at roll and yaw only
        roll_yaw_rate = math.sqrt(roll_rate * roll_rate + yaw_rate * yaw_rate)

        # The stages only move forward, except that a bank wobble during the pull goes back to
        # levelling: the levelling roll itself is faster than the stop threshold, so going back to
        # "stop the rotation" on rate alone would fight it tick by tick.
        stage = self.recovery_stage
        if stage != "recovered":
            if abs(bank) < self._recovered_bank and rate < self._recovered_rate and pitch >= self._recovered_pitch:
                self.recovered_time = time_s
                stage = "recovered"
            elif stage == "stop_rotation" and roll_yaw_rate > self._stop_rate:
                pass
            elif stage == "pull_out" and abs(bank) < 2.0 * self._pull_bank:
                pass  # hysteresis: a small bank wobble does not drop the pull
            elif abs(bank) > self._pull_bank:
                stage = "level_wings"
            else:
                stage = "pull_out"
        self.recovery_stage = stage

        if stage == "recovered":
            # wings level by the stabilize laws; the elevator stays on the pitch-rate loop below
            # (holding level flight), so its trim carries over instead of jumping
            aileron, _, rudder = self._stabilize(
                bank, pitch, roll_rate, pitch_rate, yaw_rate, scale,
                target_bank=0.0, target_pitch=self._pitch_trim, rudder_stick=0.0,
            )
        elif stage == "stop_rotation":
            # the roll damper alone: the roll mode settles within a controller tick, so a larger or
            # unscheduled gain limit-cycles full left / full right at 40 Hz instead of stopping faster
            aileron = -scale * c["roll_kd"] * roll_rate
            rudder = -c["recover_yaw_kd"] * yaw_rate
        else:
            aileron = self._roll_to(0.0, bank, roll_rate, scale)
            rudder = -scale * c["yaw_kd"] * yaw_rate

        # Elevator: a pitch-rate loop in every stage. While stopping the rotation and rolling level
        # the wing is unloaded (q -> 0: breaks a stall, and pulling while banked would tighten a
        # spiral); the pull-out then commands a pitch rate towards the recovery pitch. Every
        # command is capped by the load factor: in a steady pull the wing carries V*q/g besides
        # gravity's cos(pitch)*cos(bank), so q_max = g (n_max - cos(pitch) cos(bank)) / V. At dive
        # speeds the glider pulls g's with the elevator neutral, so the cap matters in every stage.
        speed = airspeed if airspeed > 1.0 else 1.0
        max_pitch_rate = STANDARD_GRAVITY * (c["max_load_factor"] - math.cos(pitch) * math.cos(bank)) / speed
        if stage == "pull_out":
            pitch_rate_command = c["recover_pitch_rate_gain"] * (self._recover_pitch - pitch)
        elif stage == "recovered":
            pitch_rate_command = c["recover_pitch_rate_gain"] * (self._pitch_trim - pitch)
        else:
            pitch_rate_command = 0.0
        pitch_rate_error = min(max_pitch_rate, pitch_rate_command) - pitch_rate
        loop_elevator = c["elevator_trim"] + scale * (c["recover_q_kp"] * pitch_rate_error + self._pitch_rate_integral)
        # while stopping the rotation: neutral or forward stick only, up elevator keeps a spinning
        # wing stalled
        elevator = min(loop_elevator, c["elevator_trim"]) if stage == "stop_rotation" else loop_elevator
        # the integral trims the elevator the dive speed needs; it runs only while its output is
        # what is flown, neither saturated nor overridden (anti-windup)
        if elevator == loop_elevator and -1.0 < elevator < 1.0:
            self._pitch_rate_integral += c["recover_q_ki"] * pitch_rate_error * dt
        return clip_unit(aileron), clip_unit(elevator), clip_unit(rudder)
