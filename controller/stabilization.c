/*
 * MatrixPilot-style stabilization and dive/spin recovery: the control laws of fastrot.controller,
 * whose module docstring describes them (modes, recovery stages, gain scheduling). fastrot.controller
 * validates the configuration and wraps this state for Python; the co-simulation loop
 * (loop/cosim_loop.c) calls fastrot_controller_update itself at each controller tick.
 *
 * It replaced the Python version of the same laws to move the controller ticks into C; every
 * expression keeps that version's order of operations, and all nine scenarios flew the same to the
 * bit after the move (x86-64).
 */
#include <math.h>
#include <stdint.h>

#define EXPORT __attribute__((visibility("default")))

#define STANDARD_GRAVITY 9.80665 /* m/s^2 */
static const double PI = 3.14159265358979323846;

/* fastrot.controller.MODES, in order */
enum { MANUAL, STABILIZE, RECOVER };
/* fastrot.controller.RECOVERY_STAGES, in order; NO_STAGE outside "recover" */
enum { NO_STAGE = -1, STOP_ROTATION, LEVEL_WINGS, PULL_OUT, RECOVERED };

/* fastrot.controller.DEFAULT_CONFIG's keys, angles in radians (fastrot.controller._ControllerConfig
 * mirrors this struct). */
typedef struct {
    double rollKp, rollKd, pitchKp, pitchKd, yawKd, turnElevatorMix, elevatorTrim;
    double pitchTrim, maxBank, maxPitchOffset;
    double referenceAirspeed, minGainScale, maxGainScale;
    double stopRate, recoverYawKd;
    double pullBank, recoverPitch, recoverPitchRateGain, maxLoadFactor, recoverQKp, recoverQKi;
    double recoveredBank, recoveredRate, recoveredPitch;
} ControllerConfig;

/* fastrot.controller._ControllerState mirrors this struct (fastrot_controller_size checks). */
typedef struct {
    ControllerConfig config;
    int64_t mode;              /* of the last update; -1 before the first */
    int64_t stage;             /* the recovery stage of the last update, NO_STAGE outside "recover" */
    int64_t recovered;         /* 1 once the current recovery reached wings level, pulled out */
    double recoveredTime;      /* when it did (s) */
    int64_t updated;           /* 1 after the first update */
    double lastTime;           /* of the last update (s) */
    double pitchRateIntegral;  /* the recovery's pitch-rate loop */
    double lastElevator;       /* the elevator of the last update */
} Controller;

EXPORT int64_t fastrot_controller_size(void) { return (int64_t)sizeof(Controller); }

static double clip_unit(double value) { return value < -1.0 ? -1.0 : value > 1.0 ? 1.0 : value; }

static double wrap_pi(double angle) { return remainder(angle, 2.0 * PI); }

/* Python's min and max of two numbers: the first unless the second is smaller (larger). */
static double min2(double a, double b) { return b < a ? b : a; }
static double max2(double a, double b) { return b > a ? b : a; }

static double gain_scale(const ControllerConfig *c, double airspeed) {
    if (!(airspeed > 0.0)) return c->maxGainScale; /* also catches NaN: the most authority allowed */
    return min2(c->maxGainScale, max2(c->minGainScale, c->referenceAirspeed / airspeed));
}

static double roll_to(const ControllerConfig *c, double targetBank, double bank, double rollRate, double scale) {
    return scale * (c->rollKp * wrap_pi(targetBank - bank) - c->rollKd * rollRate);
}

static void stabilize(const ControllerConfig *c, double bank, double pitch, const double rate[3], double scale,
                      double targetBank, double targetPitch, double rudderStick, double commands[3]) {
    const double aileron = roll_to(c, targetBank, bank, rate[0], scale);
    /* a banked wing needs 1/cos(bank) of the lift to hold height; capped beyond 60 deg of bank */
    const double turnLift = min2(1.0, 1.0 / max2(0.5, fabs(cos(bank))) - 1.0);
    const double elevator = c->elevatorTrim + scale * (c->pitchKp * (targetPitch - pitch) - c->pitchKd * rate[1]) +
                            c->turnElevatorMix * turnLift;
    const double rudder = rudderStick - scale * c->yawKd * rate[2];
    commands[0] = clip_unit(aileron);
    commands[1] = clip_unit(elevator);
    commands[2] = clip_unit(rudder);
}

static void recover(Controller *controller, double time, double dt, double bank, double pitch, const double rate[3],
                    double scale, double airspeed, double commands[3]) {
    const ControllerConfig *c = &controller->config;
    const double rollRate = rate[0], pitchRate = rate[1], yawRate = rate[2];
    const double bodyRate = sqrt(rollRate * rollRate + pitchRate * pitchRate + yawRate * yawRate);
    /* the pull-out itself is a pitch rate, so "still rotating" looks at roll and yaw only */
    const double rollYawRate = sqrt(rollRate * rollRate + yawRate * yawRate);

    /* The stages only move forward, except that a bank wobble during the pull goes back to
     * levelling: the levelling roll itself is faster than the stop threshold, so going back to
     * "stop the rotation" on rate alone would fight it tick by tick. */
    int64_t stage = controller->stage;
    if (stage != RECOVERED) {
        if (fabs(bank) < c->recoveredBank && bodyRate < c->recoveredRate && pitch >= c->recoveredPitch) {
            controller->recovered = 1;
            controller->recoveredTime = time;
            stage = RECOVERED;
        } else if (stage == STOP_ROTATION && rollYawRate > c->stopRate) {
            /* still rotating */
        } else if (stage == PULL_OUT && fabs(bank) < 2.0 * c->pullBank) {
            /* hysteresis: a small bank wobble does not drop the pull */
        } else if (fabs(bank) > c->pullBank) {
            stage = LEVEL_WINGS;
        } else {
            stage = PULL_OUT;
        }
    }
    controller->stage = stage;

    double aileron, rudder;
    if (stage == RECOVERED) {
        /* wings level by the stabilize laws; the elevator stays on the pitch-rate loop below
         * (holding level flight), so its trim carries over instead of jumping */
        double level[3];
        stabilize(c, bank, pitch, rate, scale, 0.0, c->pitchTrim, 0.0, level);
        aileron = level[0];
        rudder = level[2];
    } else if (stage == STOP_ROTATION) {
        /* the roll damper alone: the roll mode settles within a controller tick, so a larger or
         * unscheduled gain limit-cycles full left / full right at 40 Hz instead of stopping faster */
        aileron = -scale * c->rollKd * rollRate;
        rudder = -c->recoverYawKd * yawRate;
    } else {
        aileron = roll_to(c, 0.0, bank, rollRate, scale);
        rudder = -scale * c->yawKd * yawRate;
    }

    /* Elevator: a pitch-rate loop in every stage. While stopping the rotation and rolling level the
     * wing is unloaded (q -> 0: breaks a stall, and pulling while banked would tighten a spiral);
     * the pull-out then commands a pitch rate towards the recovery pitch. Every command is capped
     * by the load factor: in a steady pull the wing carries V*q/g besides gravity's
     * cos(pitch)*cos(bank), so q_max = g (n_max - cos(pitch) cos(bank)) / V. At dive speeds the
     * glider pulls g's with the elevator neutral, so the cap matters in every stage. */
    const double speed = airspeed > 1.0 ? airspeed : 1.0;
    const double maxPitchRate = STANDARD_GRAVITY * (c->maxLoadFactor - cos(pitch) * cos(bank)) / speed;
    double pitchRateCommand = 0.0;
    if (stage == PULL_OUT) {
        pitchRateCommand = c->recoverPitchRateGain * (c->recoverPitch - pitch);
    } else if (stage == RECOVERED) {
        pitchRateCommand = c->recoverPitchRateGain * (c->pitchTrim - pitch);
    }
    const double pitchRateError = min2(maxPitchRate, pitchRateCommand) - pitchRate;
    const double loopElevator =
        c->elevatorTrim + scale * (c->recoverQKp * pitchRateError + controller->pitchRateIntegral);
    /* while stopping the rotation: neutral or forward stick only, up elevator keeps a spinning
     * wing stalled */
    const double elevator = stage == STOP_ROTATION ? min2(loopElevator, c->elevatorTrim) : loopElevator;
    /* the integral trims the elevator the dive speed needs; it runs only while its output is what
     * is flown, neither saturated nor overridden (anti-windup) */
    if (elevator == loopElevator && -1.0 < elevator && elevator < 1.0) {
        controller->pitchRateIntegral += c->recoverQKi * pitchRateError * dt;
    }
    commands[0] = clip_unit(aileron);
    commands[1] = clip_unit(elevator);
    commands[2] = clip_unit(rudder);
}

/* The surface commands (aileron, elevator, rudder) in [-1, 1] for this controller tick, from the
 * attitude `dcm` (body -> NED, row-major), the gyro `rate` (rad/s), `airspeed` (m/s) and the
 * `stick`. Returns 0, or 1 if `time` is before the last update's (nothing is changed then). */
EXPORT int fastrot_controller_update(Controller *controller, double time, int64_t mode, const double dcm[9],
                                     const double rate[3], double airspeed, const double stick[3],
                                     double commands[3]) {
    const double dt = controller->updated ? time - controller->lastTime : 0.0;
    if (dt < 0.0) return 1;
    controller->updated = 1;
    controller->lastTime = time;
    const int entering = mode != controller->mode;
    controller->mode = mode;
    const ControllerConfig *c = &controller->config;

    if (mode == MANUAL) {
        controller->stage = NO_STAGE;
        for (int i = 0; i < 3; ++i) commands[i] = clip_unit(stick[i]);
    } else {
        const double bank = atan2(dcm[7], dcm[8]);
        const double pitch = -asin(max2(-1.0, min2(1.0, dcm[6])));
        const double scale = gain_scale(c, airspeed);
        if (mode == STABILIZE) {
            controller->stage = NO_STAGE;
            stabilize(c, bank, pitch, rate, scale, stick[0] * c->maxBank, c->pitchTrim + stick[1] * c->maxPitchOffset,
                      stick[2], commands);
        } else {
            if (entering) {
                controller->recovered = 0;
                controller->stage = STOP_ROTATION;
                /* The pitch-rate loop starts from the elevator flown until now, or from the trim if
                 * that was further up: "neutral or forward stick" while the rotation is stopped, as
                 * below. From a zero-lift dive the step to the glide trim would itself be a 3 g pull
                 * while the roll is still being stopped; from a spin's full up elevator the trim
                 * unstalls the wing. */
                const double trim = c->elevatorTrim;
                controller->pitchRateIntegral = (min2(controller->lastElevator, trim) - trim) / scale;
            }
            recover(controller, time, dt, bank, pitch, rate, scale, airspeed, commands);
        }
    }
    controller->lastElevator = commands[1];
    return 0;
}
