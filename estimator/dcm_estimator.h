/*
 * fastrot DCM attitude estimator: MatrixPilot's direction-cosine-matrix estimator with the five
 * fast-rotation extensions of W. Premerlani, "Fast Rotations" (2011).
 *
 * Portable C99, no globals, no allocation: the caller owns one DcmParams, one DcmState and the
 * DcmInputs / DcmOutputs of each step. Frames and units follow docs/conventions.md:
 * R maps body (FRD) vectors to earth (NED), rates in rad/s, specific force in m/s^2.
 */
#ifndef FASTROT_DCM_ESTIMATOR_H
#define FASTROT_DCM_ESTIMATOR_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Rotation update used to advance the DCM by one gyro sample. */
typedef enum {
    DCM_UPDATE_FIRST_ORDER = 0, /* R <- R (I + [theta x]), the 2010 linearisation (seed Eq. 8) */
    DCM_UPDATE_BOOSTED = 1,     /* theta scaled by (1 + |theta|^2 / 3) (seed Eq. 9)            */
    DCM_UPDATE_EXACT = 2        /* the exponential map (Rodrigues' formula)                    */
} DcmRotationUpdate;

/* Parameters: settable between steps; dcm_default_params() gives the defaults. */
typedef struct {
    double kpRollPitch;            /* 1/s, proportional gain on e_rp            */
    double kiRollPitch;            /* 1/s^2, integral gain on e_rp              */
    double kpYaw;                  /* 1/s, proportional gain on e_yaw           */
    double kiYaw;                  /* 1/s^2, integral gain on e_yaw             */
    int dizzyProof;                /* freeze the integrators above spinRateLimit */
    double spinRateLimit;          /* rad/s                                      */
    int variableGain;              /* boost kp with the spin rate                */
    double gainBoostStart;         /* rad/s, boost 1 below                       */
    double gainBoostEnd;           /* rad/s, boost end/start above               */
    int gyroCalibration;           /* in-flight gyro gain calibration (Eq. 7)    */
    double gyroCalibrationTau;     /* s                                          */
    int gyroCalibrationBoost;      /* calibrate faster at high rates, up to critical damping */
    int gyroCalibrationAxial;      /* Eq. 7 from the feedback along the rotation axis, as a least-squares
                                      step with memory (calibrate_gains); 0: the seed's n_i P_i */
    int gyroCalibrationCrossAxis;  /* calibrate the whole gyro sensitivity matrix, its cross-axis
                                      terms from the centripetal compensation and the feedback
                                      across the rotation axis (read_compensation), with
                                      gyroCalibrationAxial only; 0: the gains alone */
    int accelOffsetEstimation;     /* estimate a body-fixed accelerometer offset (the power-up tilt)
                                      over a rotation, with the cross-axis terms */
    double gyroCalibrationMinRate; /* rad/s                                      */
    double gyroGainLimit;          /* gains stay within 1 +/- limit              */
    int rotationUpdate;            /* DcmRotationUpdate                          */
    int magLatencyCompensation;    /* use the attitude at the magnetometer's sample instant */
    double magLatency;             /* s                                          */
    double magDeclination;         /* rad, east positive                         */
    double forwardAccelerationTau; /* s, forward-acceleration observer (0: no forward-acceleration compensation) */
    int magLevelFromAccel;         /* level magnetometer samples with the accelerometer's down */
    int gpsAiding;                 /* roll-pitch reference from GPS velocity changes, while fixes come */
    double gpsLatency;             /* s, age of a GPS fix when it is handed over               */
    double gpsWindow;              /* s, shortest span of fixes one reference is taken over    */
} DcmParams;

/* One IMU sample. */
typedef struct {
    double gyro[3];     /* rad/s, body axes                                  */
    double accel[3];    /* m/s^2, specific force, body axes                  */
    double mag[3];      /* any unit, body axes; only the direction is used   */
    int32_t magCount;   /* magnetometer sample counter; a change = new sample */
    double airspeed;    /* m/s, for centripetal compensation (0 = none)      */
    double gpsVelocity[3]; /* m/s, NED, of the latest GPS fix                */
    int32_t gpsCount;   /* GPS fixes delivered so far (0: none); a change = new fix */
} DcmInputs;

/* What the estimator reports after each step. */
typedef struct {
    double q[4];              /* (w, x, y, z), w >= 0, body -> NED                 */
    double euler[3];          /* roll, pitch, yaw (rad), aerospace ZYX              */
    double dcm[3][3];         /* R, row-major: dcm[i][j] = R_(i+1)(j+1)             */
    double gyroGain[3];       /* multipliers applied to the raw gyro: gyroCorrection's diagonal */
    double gyroCorrection[3][3]; /* the matrix applied to the raw gyro, row-major (calibrated:
                                    the inverse of the gyro's sensitivity matrix)              */
    double accelOffset[3];    /* m/s^2, estimated body-fixed offset taken off the accelerometer */
    double gyroDrift[3];      /* integral term omega_I, rad/s                       */
    double feedback[3];       /* proportional term omega_P, rad/s                   */
    double spinRate;          /* |gain-corrected gyro|, rad/s                       */
    double gainBoost;         /* kp multiplier in use                               */
    int integratorsFrozen;    /* 1 while the dizzy-proof freeze (or its hold) is on */
    int calibrating;          /* 1 while the gyro gains are being updated           */
    double errorRollPitch;    /* |e_rp|, rad                                        */
    double errorYaw;          /* |e_yaw|, rad                                       */
    int32_t rejectedSamples;  /* samples refused as non-finite or implausible       */
} DcmOutputs;

/* Status of one step. */
typedef enum {
    DCM_OK = 0,
    DCM_WARNING_REJECTED = 1, /* the sample was rejected; the state holds                 */
    DCM_ERROR_BAD_STEP = 2,   /* h not positive and finite (or above 1000 s); nothing changed */
    DCM_ERROR_BAD_ARGUMENT = 3 /* NULL pointer or a parameter out of range (see
                                  dcm_invalid_parameter); nothing changed                     */
} DcmStatus;

/* Attitude history for magnetometer latency compensation: a ring of past attitudes. Large enough
 * for a 1 s latency at 1 kHz. */
#define DCM_HISTORY_LENGTH 1024
/* GPS fixes remembered for the reference's window (16: 4 s at 4 Hz). */
#define DCM_GPS_FIXES 16

/* The whole estimator state: plain data without pointers, so copying the struct (memcpy) is a
 * complete snapshot (FMU state get/set and serialisation rely on that). Treat it as opaque. */
typedef struct {
    int initialised;          /* 0 until the first usable accelerometer sample                   */
    int headingInitialised;   /* 0 until a magnetometer sample has set the heading               */
    double time;              /* s since instantiation (sum of h, rejected samples included)      */
    double R[3][3];           /* body -> NED                                                      */
    double gyroGain[3];
    double gainCovariance[3][3]; /* how well each combination of gain errors is known (I: not at
                                    all; see calibrate_gains)                                     */
    double gyroCross[3][3];   /* X, zero diagonal: the correction is (I + X) diag(gyroGain)      */
    double accelOffset[3];    /* m/s^2, taken off each accelerometer sample                       */
    double crossCovariance[9][9]; /* how well X's six terms and the offset's three are known, in
                                     units of their power-up tolerances (I: not at all; see
                                     read_compensation)                                            */
    double omegaI[3];         /* integral feedback, rad/s                                         */
    double yawErrorEarth;     /* held heading error (sine form) about the earth vertical          */
    double previousGyro[3];   /* raw gyro of the last accepted sample, for the rate trend         */
    double previousGyroTime;  /* s, when it was taken                                             */
    int havePreviousGyro;
    double airspeedEstimate;  /* m/s, the forward-acceleration observer's airspeed                */
    double forwardAccelerationOffset; /* m/s^2, its estimate of dV/dt - (accel_x + g R[2][0])     */
    double forwardAcceleration; /* m/s^2, dV/dt along body x                                      */
    int haveAirspeed;
    int32_t lastMagCount;
    int haveMagCount;
    double historyTime[DCM_HISTORY_LENGTH];
    double historyR[DCM_HISTORY_LENGTH][3][3];
    double downEarthTotal[3]; /* running sum of the accelerometer's down in estimated earth axes  */
    double historyDownTotal[DCM_HISTORY_LENGTH][3]; /* downEarthTotal as each entry was stored    */
    int accelScattered;       /* 1 if the down vectors scattered over the last revolution, as
                                 judged at the last magnetometer sample                           */
    double forceEarthTotal[3]; /* m/s, running integral of R accel: the estimate's velocity change
                                  less gravity's                                                  */
    double historyForceTotal[DCM_HISTORY_LENGTH][3]; /* forceEarthTotal as each entry was stored  */
    int32_t lastGpsCount;
    double gpsFixTime[DCM_GPS_FIXES];        /* s, when each remembered fix was measured       */
    double gpsFixVelocity[DCM_GPS_FIXES][3]; /* m/s, NED                                      */
    double gpsFixForceTotal[DCM_GPS_FIXES][3]; /* forceEarthTotal at that instant              */
    int gpsFixHead;           /* index of the newest remembered fix */
    int gpsFixCount;          /* number of remembered fixes         */
    double gpsErrorEarth[3];  /* held roll-pitch error from the GPS, earth axes (z = 0)           */
    double gpsErrorTime;      /* s, when it was formed                                            */
    int haveGpsError;
    double integratorsHeldUntil; /* s, the integrators hold until then after a fast rotation     */
    int historyHead;          /* index of the newest entry  */
    int historyCount;         /* number of valid entries    */
    DcmOutputs out;           /* outputs of the last step   */
} DcmState;

void dcm_default_params(DcmParams *params);
/* NULL if every parameter is usable, else the name of the first one that is not (non-finite, a
 * negative gain, a non-positive boost start or time constant, a switch other than 0/1, ...).
 * dcm_step refuses to run with such parameters (DCM_ERROR_BAD_ARGUMENT). */
const char *dcm_invalid_parameter(const DcmParams *params);
/* NULL if the sample is acceptable, else a short reason naming the offending input
 * (e.g. "gyro (not finite)"); dcm_step rejects such a sample (DCM_WARNING_REJECTED). */
const char *dcm_invalid_input(const DcmInputs *in);
/* Set the state to its just-instantiated value. */
void dcm_reset(DcmState *state);
/* Consume one IMU sample and advance the estimate by h seconds. The sample belongs to the
 * estimator's current time t (the start of the step): errors are formed with the attitude at t,
 * the gyro is integrated over [t, t + h], and state->out afterwards holds the estimate at t + h.
 * A new magnetometer sample (magCount changed) is taken as measured at t - magLatency. */
DcmStatus dcm_step(DcmState *state, const DcmParams *params, const DcmInputs *in, double h);

#ifdef __cplusplus
}
#endif
#endif
