/*
 * fastrot DCM attitude estimator: MatrixPilot's direction-cosine-matrix estimator with the five
 * fast-rotation extensions of W. Premerlani, "Fast Rotations" (2011), called "the seed" below
 * (shared/seed/000_f4e67fc7a85ed064.txt; equation numbers refer to it).
 *
 * One step, in order (dcm_step):
 *   1. check the parameters, h and the sample; a bad sample is counted and changes nothing but
 *      the clock;
 *   2. initialise roll and pitch from the first usable accelerometer sample, yaw from the
 *      magnetometer (or from its first sample, if it comes later);
 *   3. spin rate |Omega| of the corrected gyro Omega = (I + X) diag(gyroGain) gyro (no feedback terms:
 *      feeding the feedback into the boost would be positive feedback);
 *   4. roll-pitch error e_rp = d_meas x d_est (accelerometer against the DCM's bottom row), or,
 *      while the accelerometer's down vectors scatter, or while calibrating with a "down" that is
 *      mostly the centripetal model's at rates the GPS's delay allows, from the GPS velocity's
 *      change against the accelerometer integrated in estimated earth axes (fastrot's addition,
 *      gpsAiding);
 *   5. heading error e_yaw from the magnetometer, recomputed at each new sample and held; the
 *      sample is levelled with the accelerometer's down averaged over the last revolution
 *      (fastrot's addition, magLevelFromAccel);
 *   6. PI drift compensation: omega_P = boost (kp e), d omega_I/dt = ki e unless dizzy-proof
 *      frozen (and for 1 / kp after a fast rotation);
 *   7. gyro gain calibration (Eq. 7), from the magnetometer's feedback alone while the
 *      accelerometer's down vectors scatter, at a rate that rises with the gain boost up to
 *      critical damping (fastrot's addition, gyroCalibrationBoost); only the feedback's part
 *      along the rotation axis is read, and spread over the axes as a least-squares step that
 *      remembers which combinations of gains earlier rotations measured, and averages once a
 *      combination has been measured long enough (fastrot's addition, gyroCalibrationAxial;
 *      calibrate_gains);
 *      and beyond the diagonal, the gyro's cross-axis terms from the centripetal compensation and
 *      the feedback across the rotation axis, with a body-fixed accelerometer offset (fastrot's
 *      addition, gyroCalibrationCrossAxis and accelOffsetEstimation; read_compensation);
 *   8. rotation update R <- R U(theta), theta = (Omega + omega_P + omega_I) h (Eq. 8 / Eq. 9 /
 *      exact), then renormalisation; the gyro part of theta carries the rate's trend over the
 *      step (see gyro_angle);
 *   9. outputs.
 *
 * Frames (docs/conventions.md): R maps body (FRD) vectors to earth (NED), so R's third row is
 * the earth "down" axis in body coordinates, and dR/dt = R [omega x] for the body rate omega.
 * A body-axis correction omega moves the estimated down vector d_est = R^T (0,0,1) as
 * d(d_est)/dt = d_est x omega; with omega = kp (d_meas x d_est) this is kp (d_meas - (d_meas.d_est)
 * d_est), i.e. d_est turns toward d_meas. With these definitions the seed's Equations 1-6 hold
 * with the same Kp and Ki.
 */
#include "dcm_estimator.h"

#include <math.h>
#include <string.h>

#define DCM_PI 3.14159265358979323846
#define DCM_DEG (DCM_PI / 180.0)
#define STANDARD_GRAVITY 9.80665 /* m/s^2 */

/* Largest plausible sample (the FMU's bad-input rules): beyond these a reading is a sensor fault. */
#define MAX_GYRO_COMPONENT 100.0                  /* rad/s */
#define MAX_ACCEL_NORM (50.0 * STANDARD_GRAVITY)  /* m/s^2 */

/* Below 0.1 g of (centripetally compensated) specific force the accelerometer says nothing about
 * "down" (free fall, ballistic hand launch): roll-pitch correction is skipped for that sample. */
#define FREE_FALL_ACCEL (0.1 * STANDARD_GRAVITY)

/* A magnetometer sample whose horizontal projection (in earth axes) is below this fraction of
 * its length points almost straight up or down: its heading is meaningless, so it is skipped. */
#define MIN_HORIZONTAL_FIELD_FRACTION 0.01

/* The accelerometer's down vectors over a revolution are trusted (for levelling the magnetometer
 * and for the gyro calibration) only if their mean is at least this long: unit vectors spread by
 * about 37 deg (see revolution_down). */
#define MIN_ACCEL_AGREEMENT 0.8

/* Steps longer than this are refused: nothing an IMU produces, and it keeps every product of
 * rates and h far from overflow. */
#define MAX_STEP 1000.0 /* s */
/* The GPS reference replaces the accelerometer's only while it is fresh: formed within this long
 * (a 4 Hz receiver forms one every 0.25 s). */
#define GPS_REFERENCE_LIFETIME 1.0 /* s */
/* Fixes further apart than gpsWindow plus this are not compared (a GPS outage in between). */
#define GPS_MAX_EXTRA_SPAN 1.0 /* s */
/* Fixes come at whole multiples of their period, so a span can be gpsWindow exactly: this much
 * slack keeps the last bit of the clock (a sum of step sizes) from deciding which fix is used. */
#define GPS_SPAN_SLACK 1e-9 /* s */
/* The GPS reference stands in for a model-dominated accelerometer only while the proportional
 * loop's gain times the reference's delay stays within this (see model_dominated). */
#define MAX_GPS_DELAY_GAIN 0.25
/* How long the gyro calibration remembers which combination of gain errors a rotation measured
 * (calibrate_gains, age_gain_information): as long as the gains can be trusted not to have drifted.
 * Near C = 0 the relaxation adds h / GAIN_MEMORY_TIME to C's diagonal, a random walk of the gain
 * errors in units of C = I, the power-up uncertainty: the MPU-6000's scale-factor tolerance, +/-3 %
 * (PS-MPU-6000A-00 rev. 3.4, table 6.1). What they drift by is the same table's "sensitivity scale
 * factor variation over temperature", +/-2 % over -40..+85 C, at worst 2 % in the 60 K from 25 C:
 * 0.033 %/K; and a board in a fuselage changes its temperature by at most 5 C/min (the rate of RTCA
 * DO-160G section 5, category B, equipment in a non-temperature-controlled internal section, as
 * test laboratories summarise it; the standard itself was not at hand). At worst a
 * gain drifts by 0.17 % a minute, the time between two rotations of a calibration flight: C's
 * diagonal should grow by (0.17 / 3)^2 = 0.0031 a minute, GAIN_MEMORY_TIME = 60 s / 0.0031 = 19 000 s.
 * (The earlier 300 s let it grow by 0.2 a minute, 1.3 % of drift a minute, 40 K/min: in
 * three_axis flown roll first the roll gain, known to 0.02 % after the roll, was at C_xx = 0.12 again
 * 34 s later, and the spin's roll-dominated entry moved it to +1.2 %, +0.66 % at the spin's end.) A
 * random walk understates a steady temperature ramp over longer gaps (0.5 % against 1.7 % in
 * 10 min at the worst rate). */
#define GAIN_MEMORY_TIME 20000.0 /* s, about 5.5 h */
/* The smallest weight a_i = n_i^2 with which a rotation about n takes part in calibrating axis i's gain
 * (calibrate_gains). The feedback along n measures a . delta only to within the drift estimate's
 * error over the rate: 0.05-0.07 deg/s at 70 deg/s in three_axis's loops flown after its spin, 0.1 %. Read
 * as axis i's gain error it is amplified by 1 / a_i, and below 0.1 % / 3 % (the MPU-6000's
 * power-up scale-factor tolerance, table 6.1) = 0.033 it says less about that gain than the
 * tolerance already does. */
#define MIN_GAIN_EXCITATION 0.033
/* The least by which the gyro calibration's gate (calibrate_gains) takes a gain to be possibly off,
 * however well C says a rotation has pinned it: the MPU-6000's power-up scale-factor tolerance,
 * +/-3 % (table 6.1; C = I's unit in GAIN_MEMORY_TIME). C knows only what the gyro's gains have
 * been measured to; what P along the rotation axis reads as gain error also changes with the
 * rate for reasons C does not model (the first-order update's theta^2 / 3: 0.26 % at 33 RPM and
 * 1.4 % at 78 RPM, 40 Hz, seed_gyro_calibration), and a gate at gyroGainLimit sqrt(C_ii) alone
 * held that shadow's gain at 0.82 % instead of 1.41 % after 33 RPM had pinned it (C_zz ~ 1e-4).
 * Measured: three_axis passes on seeds 15, 0-4 with 2, 3 and 5 % (spin yaw within 0.028, 0.015,
 * 0.026 %); with no C at all (gyroGainLimit for every axis) two of the six fail. */
#define MIN_GATED_GAIN_ERROR 0.03
/* How long the gyro calibration measures a combination of gain errors at its full rate before it
 * averages (calibrate_gains), in units of its loop's time constant 2 / K: by x = 8 the envelope
 * (1 + x) e^-x of the loop's response has brought the largest error it takes (gyroGainLimit, 10 %)
 * down to 0.03 %, the wander the full rate itself leaves (three_axis's settled spin: a . delta
 * 0.037 % RMS, seeds 0-8 and 15). Measured there (spin yaw gain, seeds 0-8 and 15, at most): 6
 * 0.078 %, 7 0.036 %, 8 0.054 %, 9 0.081 %; 5 averaged before the spin's entry had settled (0.151 %),
 * 10 and 12 too late (0.096 and 0.113 %); without it 0.149 %. */
#define SETTLED_DECAY 8.0
/* The units of the cross-axis calibration's unknowns (read_compensation), what they can be at power up: the MPU-6000's
 * cross-axis sensitivity, +/-2 % (PS-MPU-6000A-00 rev. 3.4, table 6.1), and the accelerometer's
 * offset from zeroing it on a board tilted by up to 2 deg, g sin(2 deg). */
#define CROSS_AXIS_TOLERANCE 0.02
#define ACCEL_OFFSET_TOLERANCE (STANDARD_GRAVITY * 0.0349)
/* The estimated offset stays within this (m/s^2); the cross-axis terms within gyroGainLimit. */
#define ACCEL_OFFSET_LIMIT (5.0 * ACCEL_OFFSET_TOLERANCE)
/* A cross-axis reading is taken only while it is at most this many times what the remaining
 * tolerances could give (cross_axis_bound): beyond it the loop has not caught up with the rotation (its start, a
 * change of axis) or a reference is off. */
#define CROSS_AXIS_GATE 3.0
/* A direction whose reading would move the unknowns by less than this (h^T C h) is not taken. */
#define MIN_CROSS_AXIS_SENSITIVITY 1e-12
/* The feedback across the axis is read only while the references' error is within this (rad,
 * about 3 deg; read_across_axis): the largest standing error the tolerances give, the cross-axis
 * terms' 2.8 % of a column and the power-up tilt's 2 deg, is about that. */
#define MAX_ACROSS_AXIS_ERROR 0.05

/* ------------------------------------------------------------------------------------------ */
/* Small vector helpers on double[3].                                                          */

static double dot3(const double a[3], const double b[3]) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

static void cross3(const double a[3], const double b[3], double out[3]) {
    const double x = a[1] * b[2] - a[2] * b[1];
    const double y = a[2] * b[0] - a[0] * b[2];
    const double z = a[0] * b[1] - a[1] * b[0];
    out[0] = x;
    out[1] = y;
    out[2] = z;
}

static double norm3(const double a[3]) { return sqrt(dot3(a, a)); }

static void scale3(double a[3], double factor) {
    a[0] *= factor;
    a[1] *= factor;
    a[2] *= factor;
}

static int all_finite(const double *values, int count) {
    for (int i = 0; i < count; ++i) {
        if (!isfinite(values[i])) return 0;
    }
    return 1;
}

static double clamp(double value, double low, double high) {
    return value < low ? low : (value > high ? high : value);
}

/* out = A B for 3x3 matrices; out may alias A or B. */
static void matmul3(double A[3][3], double B[3][3], double out[3][3]) {
    double product[3][3];
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) {
            product[i][j] = A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j];
        }
    }
    memcpy(out, product, sizeof product);
}

/* out = R v */
static void times(double R[3][3], const double v[3], double out[3]) {
    for (int i = 0; i < 3; ++i) out[i] = dot3(R[i], v);
}

/* out = R^T v */
static void times_transposed(double R[3][3], const double v[3], double out[3]) {
    for (int i = 0; i < 3; ++i) out[i] = R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2];
}

/* ------------------------------------------------------------------------------------------ */
/* Rotations.                                                                                  */

/* U = I + a [theta x] + b [theta x]^2. The exact exponential (Rodrigues) has a = sin|t|/|t|,
 * b = (1 - cos|t|)/|t|^2; the first-order update of Eq. 8 has a = 1, b = 0. */
static void update_matrix(const double theta[3], double a, double b, double U[3][3]) {
    const double x = theta[0], y = theta[1], z = theta[2];
    U[0][0] = 1.0 - b * (y * y + z * z);
    U[1][1] = 1.0 - b * (x * x + z * z);
    U[2][2] = 1.0 - b * (x * x + y * y);
    U[0][1] = -a * z + b * x * y;
    U[1][0] = a * z + b * x * y;
    U[0][2] = a * y + b * x * z;
    U[2][0] = -a * y + b * x * z;
    U[1][2] = -a * x + b * y * z;
    U[2][1] = a * x + b * y * z;
}

/* The exact exponential map exp([theta x]) (Rodrigues' formula). Below 1e-4 rad the Taylor
 * series to the first neglected term (|t|^4/120 ~ 1e-18) is exact in double precision and avoids
 * the cancellation in 1 - cos. */
static void rotation_exp(const double theta[3], double U[3][3]) {
    const double angle2 = dot3(theta, theta);
    double a, b;
    if (angle2 < 1e-8) {
        a = 1.0 - angle2 / 6.0;
        b = 0.5 - angle2 / 24.0;
    } else {
        const double angle = sqrt(angle2);
        a = sin(angle) / angle;
        b = (1.0 - cos(angle)) / angle2;
    }
    update_matrix(theta, a, b, U);
}

/* Rotation vector of a rotation matrix (inverse of rotation_exp for angles below pi). Used only
 * to interpolate between two stored attitudes one step apart, where the angle is small. */
static void rotation_log(double U[3][3], double theta[3]) {
    double axis_sin[3] = {0.5 * (U[2][1] - U[1][2]), 0.5 * (U[0][2] - U[2][0]),
                          0.5 * (U[1][0] - U[0][1])};
    const double sin_angle = norm3(axis_sin);
    const double cos_angle = 0.5 * (U[0][0] + U[1][1] + U[2][2] - 1.0);
    const double angle = atan2(sin_angle, cos_angle);
    /* angle / sin(angle) -> 1 as the angle -> 0 */
    const double factor = sin_angle > 1e-12 ? angle / sin_angle : 1.0;
    theta[0] = factor * axis_sin[0];
    theta[1] = factor * axis_sin[1];
    theta[2] = factor * axis_sin[2];
}

/* MatrixPilot-style renormalisation: share the orthogonality error of the first two rows equally
 * between them, rebuild the third as their cross product, normalise all three. The first two rows
 * are normalised beforehand so that the correction stays well conditioned even after a large
 * first-order step (whose rows grow by sqrt(1 + |theta|^2)). Rows are exact unit vectors
 * afterwards (1/sqrt, not MatrixPilot's Taylor approximation, which leaves a small scale bias at
 * large first-order steps). */
static void renormalise(double R[3][3]) {
    scale3(R[0], 1.0 / norm3(R[0]));
    scale3(R[1], 1.0 / norm3(R[1]));
    const double error = dot3(R[0], R[1]);
    double row0[3], row1[3];
    for (int j = 0; j < 3; ++j) {
        row0[j] = R[0][j] - 0.5 * error * R[1][j];
        row1[j] = R[1][j] - 0.5 * error * R[0][j];
    }
    memcpy(R[0], row0, sizeof row0);
    memcpy(R[1], row1, sizeof row1);
    cross3(R[0], R[1], R[2]);
    for (int i = 0; i < 3; ++i) scale3(R[i], 1.0 / norm3(R[i]));
}

/* R from roll and pitch (yaw 0) and then yaw: R = Rz(yaw) Ry(pitch) Rx(roll) (aerospace ZYX). */
static void dcm_from_euler(double roll, double pitch, double yaw, double R[3][3]) {
    const double cr = cos(roll), sr = sin(roll);
    const double cp = cos(pitch), sp = sin(pitch);
    const double cy = cos(yaw), sy = sin(yaw);
    R[0][0] = cp * cy;
    R[0][1] = sr * sp * cy - cr * sy;
    R[0][2] = cr * sp * cy + sr * sy;
    R[1][0] = cp * sy;
    R[1][1] = sr * sp * sy + cr * cy;
    R[1][2] = cr * sp * sy - sr * cy;
    R[2][0] = -sp;
    R[2][1] = sr * cp;
    R[2][2] = cr * cp;
}

/* Rotate R about the earth vertical by angle: R <- Rz(angle) R. */
static void rotate_about_vertical(double R[3][3], double angle) {
    const double c = cos(angle), s = sin(angle);
    for (int j = 0; j < 3; ++j) {
        const double north = R[0][j], east = R[1][j];
        R[0][j] = c * north - s * east;
        R[1][j] = s * north + c * east;
    }
}

/* ------------------------------------------------------------------------------------------ */
/* Parameters.                                                                                 */

void dcm_default_params(DcmParams *params) {
    if (params == NULL) return;
    /* Seed, "Spinning Math": "For MatrixPilot, Kp is approximately equal to 0.15". */
    params->kpRollPitch = 0.15;
    /* The integral gain of the seed's 78 RPM dizzy test (Figures 1 vs 8). */
    params->kiRollPitch = 0.0087;
    /* Seed, "Variable Proportional Feedback Gain": the yaw loop's proportional gain "of about
     * 0.15". */
    params->kpYaw = 0.15;
    /* Estimate: no yaw integral gain is given in the seed; the roll-pitch one is reused, as the
     * yaw loop has the same structure and drift sources. */
    params->kiYaw = 0.0087;
    params->dizzyProof = 1;
    /* MatrixPilot and ArduPilot freeze the integrators at 20 deg/s (their sources); the seed's
     * text says "around 10 degrees per second", which is PX4's port. */
    params->spinRateLimit = 20.0 * DCM_DEG;
    params->variableGain = 1;
    /* Seed: gains raised linearly from 50 deg/s, up to a boost of 10 at 500 deg/s. */
    params->gainBoostStart = 50.0 * DCM_DEG;
    params->gainBoostEnd = 500.0 * DCM_DEG;
    params->gyroCalibration = 1;
    /* MatrixPilot's calibration constants (its source): active above 50 deg/s, tau 10 s,
     * gains within +/-10 % (the seed: "plus or minus 10 percent of the nominal calibration"). */
    params->gyroCalibrationTau = 10.0;
    /* fastrot's addition (not in the seed or MatrixPilot): see calibration_rate. */
    params->gyroCalibrationBoost = 1;
    /* fastrot's addition (not in the seed or MatrixPilot): see calibrate_gains. */
    params->gyroCalibrationAxial = 1;
    /* fastrot's additions (not in the seed or MatrixPilot): see read_compensation. Both are off by
     * default (docs/findings.md): with the cross-axis terms calibrated the estimate holds the
     * truth through a fast roll, and afterwards relaxes onto the accelerometer's power-up tilt,
     * which the offset's estimate cannot yet take off (in flight the feedback across a roll axis
     * carries body-fixed reference errors that are not the accelerometer's); on the flagship's
     * own sensors that relaxation is within its dizziness bound less often than without. */
    params->gyroCalibrationCrossAxis = 0;
    params->accelOffsetEstimation = 0;
    params->gyroCalibrationMinRate = 50.0 * DCM_DEG;
    params->gyroGainLimit = 0.1;
    params->rotationUpdate = DCM_UPDATE_EXACT;
    params->magLatencyCompensation = 1;
    /* Seed, "Magnetometer Latency": "In the case of MatrixPilot, the latency is 0.085 seconds." */
    params->magLatency = 0.085;
    params->magDeclination = 0.0;
    /* Bandwidth of the airspeed's part of the forward acceleration (track_forward_acceleration).
     * The accelerometer carries the fast part, so this only trades airspeed noise against how
     * quickly an accelerometer offset is learnt. Measured: 0.25 s leaves 0.055 deg (std) of pitch
     * noise at constant speed with 0.3 m/s of airspeed noise, 0.35 s 0.047 deg, and the flagship's
     * figures move by less than 0.1 deg between the two; at 0.5 s the spin's recovery loses 1.27 times
     * the altitude of the truth-flown one (bound 1.10). */
    params->forwardAccelerationTau = 0.35;
    /* fastrot's addition (not in the seed or MatrixPilot): see level_with_measured_down. */
    params->magLevelFromAccel = 1;
    /* fastrot's addition: see take_gps_fix. Acts only while GPS fixes arrive. The latency is an
     * estimate for a u-blox receiver; set the receiver's own. Half a second over two 4 Hz fixes
     * keeps 0.05 m/s of velocity noise to 0.14 m/s^2 (0.8 deg) of reference noise per fix. */
    params->gpsAiding = 1;
    params->gpsLatency = 0.1;
    params->gpsWindow = 0.5;
}

static int is_switch(int value) { return value == 0 || value == 1; }

static int in_range(double value, double low, double high) {
    return isfinite(value) && value >= low && value <= high;
}

const char *dcm_invalid_parameter(const DcmParams *p) {
    if (p == NULL) return "params";
    if (!in_range(p->kpRollPitch, 0.0, 1e3)) return "kpRollPitch";
    if (!in_range(p->kiRollPitch, 0.0, 1e3)) return "kiRollPitch";
    if (!in_range(p->kpYaw, 0.0, 1e3)) return "kpYaw";
    if (!in_range(p->kiYaw, 0.0, 1e3)) return "kiYaw";
    if (!is_switch(p->dizzyProof)) return "dizzyProof";
    if (!in_range(p->spinRateLimit, 0.0, 1e3)) return "spinRateLimit";
    if (!is_switch(p->variableGain)) return "variableGain";
    if (!in_range(p->gainBoostStart, 1e-9, 1e3)) return "gainBoostStart";
    if (!in_range(p->gainBoostEnd, 1e-9, 1e3)) return "gainBoostEnd";
    if (!is_switch(p->gyroCalibration)) return "gyroCalibration";
    if (!in_range(p->gyroCalibrationTau, 1e-9, 1e9)) return "gyroCalibrationTau";
    if (!is_switch(p->gyroCalibrationBoost)) return "gyroCalibrationBoost";
    if (!is_switch(p->gyroCalibrationAxial)) return "gyroCalibrationAxial";
    if (!is_switch(p->gyroCalibrationCrossAxis)) return "gyroCalibrationCrossAxis";
    if (!is_switch(p->accelOffsetEstimation)) return "accelOffsetEstimation";
    if (!in_range(p->gyroCalibrationMinRate, 0.0, 1e3)) return "gyroCalibrationMinRate";
    if (!in_range(p->gyroGainLimit, 0.0, 0.99)) return "gyroGainLimit";
    if (p->rotationUpdate < DCM_UPDATE_FIRST_ORDER || p->rotationUpdate > DCM_UPDATE_EXACT)
        return "rotationUpdate";
    if (!is_switch(p->magLatencyCompensation)) return "magLatencyCompensation";
    if (!in_range(p->magLatency, 0.0, 1e3)) return "magLatency";
    if (!in_range(p->magDeclination, -2.0 * DCM_PI, 2.0 * DCM_PI)) return "magDeclination";
    if (!in_range(p->forwardAccelerationTau, 0.0, 1e3)) return "forwardAccelerationTau";
    if (!is_switch(p->magLevelFromAccel)) return "magLevelFromAccel";
    if (!is_switch(p->gpsAiding)) return "gpsAiding";
    if (!in_range(p->gpsLatency, 0.0, 1e3)) return "gpsLatency";
    if (!in_range(p->gpsWindow, 0.0, 60.0)) return "gpsWindow";
    return NULL;
}

const char *dcm_invalid_input(const DcmInputs *in) {
    if (in == NULL) return "inputs";
    if (!all_finite(in->gyro, 3)) return "gyro (not finite)";
    if (!all_finite(in->accel, 3)) return "accel (not finite)";
    if (!all_finite(in->mag, 3)) return "mag (not finite)";
    if (!isfinite(in->airspeed)) return "airspeed (not finite)";
    if (!all_finite(in->gpsVelocity, 3)) return "gpsVelocity (not finite)";
    for (int i = 0; i < 3; ++i) {
        if (fabs(in->gyro[i]) > MAX_GYRO_COMPONENT) return "gyro (beyond 100 rad/s)";
    }
    if (norm3(in->accel) > MAX_ACCEL_NORM) return "accel (beyond 50 g)";
    return NULL;
}

/* ------------------------------------------------------------------------------------------ */
/* Outputs.                                                                                    */

/* Quaternion (w, x, y, z) of R, w >= 0 (Shepperd's method: divide by the largest of the four
 * candidate components so that no division is ill conditioned). */
static void quaternion_from_dcm(double R[3][3], double q[4]) {
    const double trace = R[0][0] + R[1][1] + R[2][2];
    if (trace >= R[0][0] && trace >= R[1][1] && trace >= R[2][2]) {
        const double s = 2.0 * sqrt(1.0 + trace);
        q[0] = 0.25 * s;
        q[1] = (R[2][1] - R[1][2]) / s;
        q[2] = (R[0][2] - R[2][0]) / s;
        q[3] = (R[1][0] - R[0][1]) / s;
    } else if (R[0][0] >= R[1][1] && R[0][0] >= R[2][2]) {
        const double s = 2.0 * sqrt(1.0 + R[0][0] - R[1][1] - R[2][2]);
        q[0] = (R[2][1] - R[1][2]) / s;
        q[1] = 0.25 * s;
        q[2] = (R[0][1] + R[1][0]) / s;
        q[3] = (R[0][2] + R[2][0]) / s;
    } else if (R[1][1] >= R[2][2]) {
        const double s = 2.0 * sqrt(1.0 + R[1][1] - R[0][0] - R[2][2]);
        q[0] = (R[0][2] - R[2][0]) / s;
        q[1] = (R[0][1] + R[1][0]) / s;
        q[2] = 0.25 * s;
        q[3] = (R[1][2] + R[2][1]) / s;
    } else {
        const double s = 2.0 * sqrt(1.0 + R[2][2] - R[0][0] - R[1][1]);
        q[0] = (R[1][0] - R[0][1]) / s;
        q[1] = (R[0][2] + R[2][0]) / s;
        q[2] = (R[1][2] + R[2][1]) / s;
        q[3] = 0.25 * s;
    }
    const double sign = q[0] < 0.0 ? -1.0 : 1.0;
    const double inverse_norm = sign / sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; ++i) q[i] *= inverse_norm;
}

/* atan2 returns -pi for a negative zero; the conventions want (-pi, pi]. */
static double half_open_angle(double angle) { return angle <= -DCM_PI ? DCM_PI : angle; }

static void write_attitude_outputs(DcmState *state) {
    DcmOutputs *out = &state->out;
    double (*R)[3] = state->R;
    memcpy(out->dcm, R, sizeof out->dcm);
    quaternion_from_dcm(R, out->q);
    out->euler[0] = half_open_angle(atan2(R[2][1], R[2][2]));
    out->euler[1] = asin(clamp(-R[2][0], -1.0, 1.0));
    out->euler[2] = half_open_angle(atan2(R[1][0], R[0][0]));
    memcpy(out->gyroGain, state->gyroGain, sizeof out->gyroGain);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j)
            out->gyroCorrection[i][j] = (i == j ? 1.0 : state->gyroCross[i][j]) * state->gyroGain[j];
    }
    memcpy(out->accelOffset, state->accelOffset, sizeof out->accelOffset);
    memcpy(out->gyroDrift, state->omegaI, sizeof out->gyroDrift);
}

void dcm_reset(DcmState *state) {
    if (state == NULL) return;
    memset(state, 0, sizeof *state);
    for (int i = 0; i < 3; ++i) {
        state->R[i][i] = 1.0;
        state->gyroGain[i] = 1.0;
        state->gainCovariance[i][i] = 1.0;
    }
    for (int k = 0; k < 9; ++k) state->crossCovariance[k][k] = 1.0;
    state->out.gainBoost = 1.0;
    write_attitude_outputs(state);
}

/* ------------------------------------------------------------------------------------------ */
/* Attitude history for the magnetometer latency compensation.                                 */

static void history_push(DcmState *state) {
    state->historyHead = (state->historyHead + 1) % DCM_HISTORY_LENGTH;
    state->historyTime[state->historyHead] = state->time;
    memcpy(state->historyR[state->historyHead], state->R, sizeof state->R);
    memcpy(state->historyDownTotal[state->historyHead], state->downEarthTotal,
           sizeof state->downEarthTotal);
    memcpy(state->historyForceTotal[state->historyHead], state->forceEarthTotal,
           sizeof state->forceEarthTotal);
    if (state->historyCount < DCM_HISTORY_LENGTH) ++state->historyCount;
}

/* The stored entries either side of time `when` (<= now), older and newer, and how far `when`
 * lies from the older one to the newer, in (0, 1]. Returns 0 if `when` is before the oldest entry;
 * *newer is then the oldest one (-1 if nothing is stored). */
static int history_bracket(const DcmState *state, double when, int *older, int *newer, double *fraction) {
    *newer = state->historyCount > 0 ? state->historyHead : -1;
    for (int age = 1; age < state->historyCount; ++age) {
        const int candidate = (state->historyHead - age + DCM_HISTORY_LENGTH) % DCM_HISTORY_LENGTH;
        const double t_older = state->historyTime[candidate];
        if (t_older <= when) {
            const double t_newer = state->historyTime[*newer];
            /* equal times only if a step was too short to move the clock */
            *fraction = t_newer > t_older ? (when - t_older) / (t_newer - t_older) : 0.0;
            *older = candidate;
            return 1;
        }
        *newer = candidate;
    }
    return 0;
}

/* The estimated attitude at time `when` (<= now): geodesic interpolation between the two stored
 * attitudes around it, R_k exp(f log(R_k^T R_k+1)), f = (when - t_k) / (t_k+1 - t_k), so a
 * latency that is not a whole number of steps is honoured exactly at a steady rotation. Before
 * the oldest stored attitude (the first moments of a run, or a latency longer than the history)
 * the oldest one (or the current R if nothing is stored) is carried back by the rotation the
 * gyro reports, R_oldest exp(-[Omega (t_oldest - when) x]). */
static void attitude_at(DcmState *state, double when, const double omega_gyro[3],
                        double R_at[3][3]) {
    int older, newer;
    double fraction;
    if (history_bracket(state, when, &older, &newer, &fraction)) {
        double (*R_old)[3] = state->historyR[older];
        double (*R_new)[3] = state->historyR[newer];
        double relative[3][3], theta[3], U[3][3];
        for (int i = 0; i < 3; ++i) {
            for (int j = 0; j < 3; ++j) {
                relative[i][j] = R_old[0][i] * R_new[0][j] + R_old[1][i] * R_new[1][j] +
                                 R_old[2][i] * R_new[2][j];
            }
        }
        rotation_log(relative, theta);
        scale3(theta, fraction);
        rotation_exp(theta, U);
        matmul3(R_old, U, R_at);
        return;
    }
    double back[3] = {omega_gyro[0], omega_gyro[1], omega_gyro[2]}, U[3][3];
    const double t_from = newer < 0 ? state->time : state->historyTime[newer];
    scale3(back, -(t_from - when));
    rotation_exp(back, U);
    matmul3(newer < 0 ? state->R : state->historyR[newer], U, R_at);
}

/* ------------------------------------------------------------------------------------------ */
/* Sensor errors.                                                                              */

/* The forward acceleration dV/dt along body x, for the compensation in measured_down. MatrixPilot
 * differentiates its GPS speed; differentiating the noisy airspeed needs heavy filtering, and a
 * filter lags (two 0.25 s stages lagged a 4 g pull-out's -5.4 m/s^2 by 2 m/s^2, 9 deg of "down").
 * So the fast part comes from the accelerometer itself: a_x = accel_x + g R[2][0] is dV/dt exactly
 * when the estimated attitude is right (the specific force plus gravity along body x), and as quick
 * as the accelerometer. Its error (g times the estimate's pitch error, the accelerometer's offset
 * and misalignment) is slow, and the airspeed measures it: a critically damped observer of the
 * airspeed V and of that offset b, with bandwidth 1 / tau,
 *     e = V_air - V,   b' = e / tau^2,   V' = a_x + b + 2 e / tau,   dV/dt = a_x + b,
 * lets the airspeed noise reach dV/dt only through the integrator b. Pitch stays observable: b / g
 * is the estimate's pitch error, seen with a lag of about tau. A tau below the step is taken as one
 * step (the explicit update needs h / tau <= 1). No airspeed (0) or tau = 0: no compensation. */
static void track_forward_acceleration(DcmState *state, const DcmParams *p, const DcmInputs *in, double h) {
    if (!(in->airspeed > 0.0) || !(p->forwardAccelerationTau > 0.0)) {
        state->haveAirspeed = 0;
        state->forwardAcceleration = 0.0;
        return;
    }
    const double accel_x = in->accel[0] + STANDARD_GRAVITY * state->R[2][0];
    if (!state->haveAirspeed) {
        state->airspeedEstimate = in->airspeed;
        state->forwardAccelerationOffset = 0.0;
        state->haveAirspeed = 1;
    }
    const double tau = fmax(p->forwardAccelerationTau, h);
    const double error = in->airspeed - state->airspeedEstimate;
    state->forwardAccelerationOffset += h * error / (tau * tau);
    state->forwardAcceleration = accel_x + state->forwardAccelerationOffset;
    state->airspeedEstimate += h * (state->forwardAcceleration + 2.0 * error / tau);
}

/* 1 if the accelerometer's "down" is mostly the centripetal model's, |Omega x (V, 0, 0)| > g, and
 * the proportional loop is slow enough to take the GPS reference's delay instead (take_gps_fix).
 * The model's error then dominates the reference: it is the velocity's direction off body x
 * (angle of attack, sideslip) times the rate, and the forward acceleration's, whose observer takes
 * the airspeed's rate for the acceleration along body x, while at an angle of attack alpha under
 * load the airspeed also changes by a_z sin(alpha). Measured in three_axis' loops (4 deg of alpha
 * at 4-8 g, 50-100 deg/s): the compensated accelerometer 3 m/s^2 off along x on average, always
 * about the pitch axis the same way, and clipping at its 8 g range for a second at each pull; the
 * attitude error reached 12-16 deg in every loop, and Eq. 7, reading that reference's error as
 * gyro error, moved the pitch gain by 1 % from loop to loop. The GPS reference needs no model, and
 * the larger the flight's own acceleration, the larger the velocity change it compares. But it is
 * old: its fixes span gpsWindow and arrive gpsLatency late, and a proportional loop of gain
 * K = boost kp acting on a reference delayed by T keeps correcting what it has already corrected;
 * so it is used only while K T stays within MAX_GPS_DELAY_GAIN (at the defaults, below 139 deg/s).
 * Faster (a spin's entry; a fast roll, whose compensation spikes above g at its start) the
 * instantaneous accelerometer is better: without the bound the rolling dive's peak error rose
 * from 15.9 to 19.7 deg and three_axis' spin's from 18.9 to 25.0 deg. Measured in three_axis
 * (pitch gain error after the loops): bound 0.15 -> +0.80 %, 0.2 -0.07 %, 0.25 0.00 %, 0.3
 * 0.00 %, 0.35 -0.07 % but the spin's peak error 25.9 deg. */
static int model_dominated(const DcmParams *p, const DcmInputs *in, const double omega[3],
                           double boost) {
    const double velocity[3] = {in->airspeed, 0.0, 0.0};
    double centripetal[3];
    cross3(omega, velocity, centripetal);
    const double delay_gain = boost * p->kpRollPitch * (p->gpsLatency + p->gpsWindow);
    return norm3(centripetal) > STANDARD_GRAVITY && delay_gain <= MAX_GPS_DELAY_GAIN;
}

/* Measured "down" in body axes from the accelerometer: d_meas = -a/|a| with the flight's own
 * acceleration removed, a = accel - Omega x (V, 0, 0) - (dV/dt, 0, 0): flying at airspeed V
 * along the body x axis, turning at Omega and speeding up at dV/dt, the accelerometer feels the
 * specific force Omega x v + (dV/dt, 0, 0) - g (MatrixPilot's centripetal and forward
 * compensation). Returns 0 near free fall. */
static int measured_down(const DcmState *state, const DcmInputs *in, const double omega[3], double down[3],
                         double *magnitude_out) {
    const double velocity[3] = {in->airspeed, 0.0, 0.0};
    double flight_acceleration[3];
    cross3(omega, velocity, flight_acceleration);
    flight_acceleration[0] += state->forwardAcceleration;
    for (int i = 0; i < 3; ++i) down[i] = -(in->accel[i] - flight_acceleration[i]);
    const double magnitude = norm3(down);
    if (magnitude_out != NULL) *magnitude_out = magnitude;
    if (magnitude < FREE_FALL_ACCEL) return 0;
    scale3(down, 1.0 / magnitude);
    return 1;
}

/* Rotate an earth-axes vector by the smallest rotation that takes the measured down vector
 * down_earth (the accelerometer's "down" seen through the estimate, summed over the last
 * revolution) onto the earth vertical. Returns 0 (vector unchanged) if down_earth is zero or
 * points more than 90 deg away from the vertical.
 *
 * Why: MatrixPilot takes the heading error from the magnetometer sample projected onto the
 * horizontal plane of the estimate. A tilt error delta about the horizontal axis that points to
 * magnetic north then tips the field's vertical component (sin dip) into the horizontal one (cos
 * dip) and reads as a heading error of tan(dip) delta: twice the tilt error at 63.5 deg of dip.
 * Fast rotation about a tilted axis with a gyro scale error holds a tilt error of the same order
 * as the heading error (seed Eq. 3 and the 16.7 deg of "Variable Proportional Feedback Gain"), and
 * the yaw loop turned that into a heading error 1.6-1.9 times the seed's figure about an axis 30
 * deg from the vertical (tests/test_mag_levelling.py; the flagship's transient went from 26.9 to
 * 19.0 deg). Levelled with the accelerometer, the sample carries only the estimate's heading
 * error. The accelerometer's own error leaks in instead, by the same tan(dip), but averaged over a
 * revolution (revolution_down), where body-fixed errors cancel. The estimate's error changes slowly
 * in earth axes, so the correction measured now holds for the sample's (earlier) instant too. */
static int level_with_measured_down(const double down_earth[3], double vector[3]) {
    const double length = norm3(down_earth);
    if (!(length > 0.0)) return 0;
    const double a[3] = {down_earth[0] / length, down_earth[1] / length, down_earth[2] / length};
    const double cosine = a[2];
    if (!(cosine > 0.0)) return 0;
    /* Rodrigues for the rotation taking a onto e3: axis a x e3 = (a_y, -a_x, 0), |axis| = sin. */
    const double axis[3] = {a[1], -a[0], 0.0};
    double turned[3];
    cross3(axis, vector, turned);
    const double along = dot3(axis, vector) / (1.0 + cosine);
    for (int i = 0; i < 3; ++i) vector[i] = cosine * vector[i] + turned[i] + along * axis[i];
    return 1;
}

/* Horizontal unit direction (north, east) of the magnetometer sample seen through attitude R,
 * levelled with the measured down (down_earth, in R's earth axes) unless that is NULL. Returns 0
 * for a zero or (nearly) vertical field. */
static int horizontal_field(double R[3][3], const double mag[3], const double *down_earth,
                            double *north, double *east) {
    double field_earth[3];
    times(R, mag, field_earth);
    if (down_earth != NULL) level_with_measured_down(down_earth, field_earth);
    const double horizontal = hypot(field_earth[0], field_earth[1]);
    if (!(horizontal > MIN_HORIZONTAL_FIELD_FRACTION * norm3(field_earth))) return 0;
    *north = field_earth[0] / horizontal;
    *east = field_earth[1] / horizontal;
    return 1;
}

/* The magnetometer sample's horizontal direction in earth axes, seen through the attitude at its
 * measurement instant (now - magLatency, when the latency is compensated) or through the current
 * one, levelled with down_earth unless that is NULL. Returns 0 if the sample carries no heading. */
static int sample_direction(DcmState *state, const DcmParams *p, const DcmInputs *in,
                            const double omega_gyro[3], const double *down_earth, double *north,
                            double *east) {
    double R_sample[3][3];
    if (p->magLatencyCompensation) {
        attitude_at(state, state->time - p->magLatency, omega_gyro, R_sample);
    } else {
        memcpy(R_sample, state->R, sizeof R_sample);
    }
    return horizontal_field(R_sample, in->mag, down_earth, north, east);
}

/* Heading error in sine form about the earth vertical (positive: turn the estimate clockwise
 * seen from above, i.e. toward east): the z component of (measured horizontal unit vector) x
 * (magnetic north, declination east positive). Returns 0 if the sample carries no heading. */
static int heading_error(DcmState *state, const DcmParams *p, const DcmInputs *in,
                         const double omega_gyro[3], const double *down_earth, double *sine_error) {
    double north, east;
    if (!sample_direction(state, p, in, omega_gyro, down_earth, &north, &east)) return 0;
    const double expected_north = cos(p->magDeclination), expected_east = sin(p->magDeclination);
    *sine_error = north * expected_east - east * expected_north;
    return 1;
}

/* The accelerometer's down vector in estimated earth axes, summed over the last revolution of the
 * spin (2 pi / spin rate). Centripetal compensation errors that are fixed in body axes (in a fast
 * roll the roll axis sits a tenth of a degree off body x, and omega x (V, 0, 0) is then about
 * 1 m/s^2 wrong) turn with the body and cancel over a whole revolution; over part of one they
 * would not. Returns how well the down vectors agree, the length of their mean (1: all alike), or
 * -1 if a revolution takes longer than the stored history (below about 70 deg/s at 200 Hz).
 *
 * Measured in fastrot's glider flights: a 500 deg/s rolling dive 0.92-0.99 from its second
 * second on; a spin at 45 deg angle of attack, where omega x (V, 0, 0) is tens of m/s^2 wrong,
 * 0.16-0.28, and its entry passes through 0.5-0.8. */
static double revolution_down(const DcmState *state, double spin_rate, double down_earth[3]) {
    const double start = state->time - 2.0 * DCM_PI / spin_rate; /* -inf at a zero rate */
    int first = -1, steps = 0;
    for (int age = 0; age < state->historyCount; ++age) {
        const int entry = (state->historyHead - age + DCM_HISTORY_LENGTH) % DCM_HISTORY_LENGTH;
        if (state->historyTime[entry] < start) break;
        first = entry;
        ++steps;
    }
    if (first < 0 || steps == state->historyCount) return -1.0;
    for (int i = 0; i < 3; ++i)
        down_earth[i] = state->downEarthTotal[i] - state->historyDownTotal[first][i];
    return norm3(down_earth) / steps;
}

/* ------------------------------------------------------------------------------------------ */
/* GPS reference for roll and pitch (fastrot's addition, gpsAiding).                           */

/* forceEarthTotal at time `when`, interpolated between the stored entries around it. Returns 0 if
 * `when` is older than the history. */
static int force_total_at(const DcmState *state, double when, double total[3]) {
    int older, newer;
    double fraction;
    if (!history_bracket(state, when, &older, &newer, &fraction)) return 0;
    for (int i = 0; i < 3; ++i) {
        total[i] = state->historyForceTotal[older][i] +
                   fraction * (state->historyForceTotal[newer][i] - state->historyForceTotal[older][i]);
    }
    return 1;
}

/* A new GPS fix. The accelerometer reads the specific force f = dv/dt - g. MatrixPilot removes the
 * flight's own acceleration in body axes with the velocity taken along body x (measured_down); at
 * an angle of attack that is wrong by Omega x (the velocity's part off body x) and by that part's
 * rate of change: 35 m/s^2 at the start of a pull-up, 58 m/s^2 in a spin at 22 deg
 * (tests/test_glider.py). In earth axes no velocity direction is needed. Between two fixes
 * measured at t0 and t1, T = t1 - t0 apart,
 *     the estimate's mean specific force   m = (1/T) integral of R accel dt   (forceEarthTotal),
 *     the GPS's                            r = (v1 - v0) / T - g,   g = (0, 0, 9.80665) NED,
 * and m = E r for E the estimate's attitude error. e = m x r / (|m| |r|) is its sine form, the
 * earth-axes counterpart of Eq. 1's d_meas x d_est (in unaccelerated flight it is that term seen
 * in earth axes); its vertical part, a heading error seen only while the plane accelerates
 * sideways, is dropped, so that the heading stays the magnetometer's. e is held until the next
 * fix. It replaces the accelerometer's e_rp only while that one is known to be far off: while
 * the accelerometer's down vectors scatter over a revolution (revolution_down), or, during the
 * gyro calibration, while its "down" is mostly the centripetal model's (model_dominated); and e
 * is fresh.
 * Elsewhere the accelerometer is better: at 560 deg/s of roll, where (V, 0, 0) holds, the GPS
 * reference, 0.4 s old on average and held for a quarter second, raised the rolling dive's peak
 * error from 15.9 to 26.5 deg. Each fix is taken at its measurement instant, gpsLatency before
 * it is handed over, and compared with the newest fix at least gpsWindow older (velocity noise
 * enters r divided by T). ArduPilot's DCM compares the same two quantities. */
static void take_gps_fix(DcmState *state, const DcmParams *p, const DcmInputs *in) {
    const double when = state->time - p->gpsLatency;
    double total[3];
    if (!force_total_at(state, when, total)) return;
    for (int age = 0; age < state->gpsFixCount; ++age) {
        const int k = (state->gpsFixHead - age + DCM_GPS_FIXES) % DCM_GPS_FIXES;
        const double span = when - state->gpsFixTime[k];
        if (span < p->gpsWindow - GPS_SPAN_SLACK || !(span > 0.0)) continue;
        if (span <= p->gpsWindow + GPS_MAX_EXTRA_SPAN) {
            double m[3], r[3];
            for (int i = 0; i < 3; ++i) {
                m[i] = (total[i] - state->gpsFixForceTotal[k][i]) / span;
                r[i] = (in->gpsVelocity[i] - state->gpsFixVelocity[k][i]) / span;
            }
            r[2] -= STANDARD_GRAVITY;
            const double m_norm = norm3(m), r_norm = norm3(r);
            if (m_norm > FREE_FALL_ACCEL && r_norm > FREE_FALL_ACCEL) {
                cross3(m, r, state->gpsErrorEarth);
                scale3(state->gpsErrorEarth, 1.0 / (m_norm * r_norm));
                state->gpsErrorEarth[2] = 0.0;
                state->gpsErrorTime = state->time;
                state->haveGpsError = 1;
            }
        }
        break;
    }
    state->gpsFixHead = (state->gpsFixHead + 1) % DCM_GPS_FIXES;
    state->gpsFixTime[state->gpsFixHead] = when;
    memcpy(state->gpsFixVelocity[state->gpsFixHead], in->gpsVelocity, sizeof in->gpsVelocity);
    memcpy(state->gpsFixForceTotal[state->gpsFixHead], total, sizeof total);
    if (state->gpsFixCount < DCM_GPS_FIXES) ++state->gpsFixCount;
}

/* ------------------------------------------------------------------------------------------ */
/* Initialisation.                                                                             */

/* Turn the estimate about the earth vertical so that the magnetometer sample points to magnetic
 * north: the heading is set outright, not pulled round by the slow yaw loop. The sample is seen
 * through the attitude at its measurement instant, as for the heading error. The history is
 * restarted so that later latency look-ups do not mix attitudes from before and after the turn.
 * Returns 0 if the sample carries no heading. */
static int set_heading(DcmState *state, const DcmParams *p, const DcmInputs *in,
                       const double omega_gyro[3]) {
    double north, east;
    if (!sample_direction(state, p, in, omega_gyro, NULL, &north, &east)) return 0;
    rotate_about_vertical(state->R, p->magDeclination - atan2(east, north));
    state->headingInitialised = 1;
    state->historyCount = 0;
    state->gpsFixCount = 0; /* their force integrals were taken in the old heading */
    return 1;
}

/* Roll and pitch from the accelerometer's down vector (d = R's third row =
 * (-sin pitch, sin roll cos pitch, cos roll cos pitch)); yaw from the magnetometer. Without a
 * magnetometer sample yet, yaw starts at 0 (north) and the first usable sample sets it (see
 * dcm_step). Returns 0 if the accelerometer gives no "down". */
static int initialise(DcmState *state, const DcmParams *p, const DcmInputs *in,
                      const double omega_gyro[3]) {
    double down[3];
    if (!measured_down(state, in, omega_gyro, down, NULL)) return 0;
    const double roll = atan2(down[1], down[2]);
    const double pitch = atan2(-down[0], sqrt(down[1] * down[1] + down[2] * down[2]));
    dcm_from_euler(roll, pitch, 0.0, state->R);
    state->historyCount = 0;
    set_heading(state, p, in, omega_gyro);
    state->initialised = 1;
    return 1;
}

/* ------------------------------------------------------------------------------------------ */
/* Gyro integration.                                                                           */

/* The raw gyro through the whole correction, (I + X) diag(gyroGain) raw: the gains on the
 * diagonal, the cross-axis terms X (zero diagonal) after them. out may alias raw. */
static void correct_gyro(const DcmState *state, const double raw[3], double out[3]) {
    double scaled[3];
    for (int i = 0; i < 3; ++i) scaled[i] = state->gyroGain[i] * raw[i];
    for (int i = 0; i < 3; ++i) {
        out[i] = scaled[i];
        for (int j = 0; j < 3; ++j)
            if (j != i) out[i] += state->gyroCross[i][j] * scaled[j];
    }
}

/* The rotation the gyro reports over the step [t, t + h]: the sample at t extrapolated with the
 * trend since the previous sample, Omega h + 1/2 dOmega/dt h^2, exact for a rate that changes
 * linearly. Omega h alone over-rotates by 1/2 alpha h^2 per step while the rotation slows: a
 * 0.5 s stop from 500 deg/s at 200 Hz would leave 1.2 deg of attitude error, a record player's
 * 3 s stop from 78 RPM at 40 Hz 3.6 deg, and the gyro calibration would learn the bias. At a
 * steady rate the trend is zero and the seed's analysis (theta = omega h) holds unchanged. The
 * current gains apply to both samples, so a gain update is not mistaken for an acceleration. */
static void gyro_angle(DcmState *state, const DcmInputs *in, double h, double angle[3]) {
    double rates[3];
    for (int i = 0; i < 3; ++i) {
        double rate = in->gyro[i];
        if (state->havePreviousGyro) {
            /* The change since the previous sample, extrapolated over h / elapsed of itself but
             * never beyond the change actually measured: after a much shorter interval (or one
             * too short to move the clock) the quotient would be noise, not a trend. */
            const double elapsed = state->time - state->previousGyroTime;
            const double reach = elapsed > h ? h / elapsed : 1.0;
            rate += 0.5 * (in->gyro[i] - state->previousGyro[i]) * reach;
        }
        rates[i] = rate * h;
    }
    correct_gyro(state, rates, angle);
    memcpy(state->previousGyro, in->gyro, sizeof state->previousGyro);
    state->previousGyroTime = state->time;
    state->havePreviousGyro = 1;
}

/* ------------------------------------------------------------------------------------------ */
/* Gyro calibration rate.                                                                      */

/* The rate r at which Eq. 7's gain errors are integrated, gain' = r n_i P_i / |Omega|. The seed
 * uses a constant filter gain, r = 1 / tau. But P is the gyro error only once the proportional
 * loop has caught up with it: an attitude error theta about the rotation axis grows at
 * |Omega| delta (delta the gain error) and the loop removes it at K = boost kp, so
 *     theta' = |Omega| delta - K theta,   delta' = -r K theta / |Omega|,
 *     delta'' + K delta' + r K delta = 0,
 * critically damped at r = K / 4, both roots at -K / 2. With a constant r the slow root is about
 * r at high rates: at 500 deg/s (K = 1.5/s) and tau = 5 s it is 0.24/s, and a 5 % error takes
 * 16.5 s to come within 0.1 %; at r = K / 4 = 0.375/s it takes 7.6 s, without overshoot.
 * gyroCalibrationBoost therefore raises r with the boost to K / 4 where that is faster than
 * 1 / tau. It never goes below 1 / tau: at low rates K / 4 is slow (27 s at x1), and a glider's
 * loops at 65 deg/s calibrated its pitch gyro to 1.9 % instead of 0.3 % (three_axis). K takes
 * the smaller of the two proportional gains, so that neither loop is driven past critical
 * damping. (fastrot's addition, not in the seed or MatrixPilot.) */
static double calibration_rate(const DcmParams *p, double boost) {
    const double fixed = 1.0 / p->gyroCalibrationTau;
    if (!p->gyroCalibrationBoost) return fixed;
    return fmax(fixed, 0.25 * boost * fmin(p->kpRollPitch, p->kpYaw));
}

/* Eq. 7 reads the proportional feedback P as the gyro error. That holds only along the rotation
 * axis n: in body axes the attitude error obeys theta' = -(gyro error) - P - Omega x theta, so
 * across the axis P settles at the gyro error less Omega x theta, and any bias of the references
 * across the axis (a body-fixed accelerometer offset, the GPS reference's own errors) holds a
 * theta that Omega x theta turns into |Omega| theta of apparent gyro error: in three_axis's spin
 * (250 deg/s) the 1.5 deg power-up tilt alone moved the roll and yaw gains by 1.2 and 1.1 %.
 * Along n, Omega x theta has no component, and P . n / |Omega| measures y = a . delta, the gain
 * errors delta weighted by a = (n_x^2, n_y^2, n_z^2): one equation for all the axes that share
 * the rotation. It is spread over them as a recursive least-squares step, along C a, where C
 * (gainCovariance) says which combinations of gain errors earlier rotations have measured, and
 * scaled so that a . step = r h y: the loop it closes with P along n stays the critically damped
 * one of calibration_rate, whatever the axis (Eq. 7's n_i P_i slows it by sum n_i^4: 0.51 in
 * three_axis's spin). C then records the direction a as measured, at the same rate r, but only
 * with a trusted reference: the magnetometer-only fallback (trusted = 0) steps the gains without
 * recording, so a later rotation does not build on it. A rotation about one body axis (C
 * diagonal) moves that axis' gain alone, as Eq. 7 does; a spin about a tilted axis, which cannot
 * tell the roll gain from the yaw gain, leaves the two correlated in C, and a later roll that
 * calibrates the roll gain corrects the yaw gain with it (three_axis flown spin first, seed 15: the
 * yaw gain ends 1.73 % off with Eq. 7, 0.60 % with this step and C = I, 0.13 % with C fading over
 * 300 s, 0.04 % over GAIN_MEMORY_TIME's 20 000 s with the excitation floor below; seeds 0-4:
 * 0.02-0.09 %); and a spin after a roll that pinned the roll gain calibrates the yaw gain alone
 * (three_axis as flown now: within 0.02 % after its spin, seeds 15, 0-4). A long
 * memory has a cost: once
 * a rotation has pinned its own direction (C a small along it), the residual of each later
 * measurement is spread onto directions that rotation barely excites, amplified by 1 / (their a):
 * in seed_final_test, 115 s about z, then tilted and turned (a_x + a_y 0.0004-0.002), the pitch gain
 * went from -1.5 % to +2.9 % off (-1.4 % with the 300 s memory). Weights below MIN_GAIN_EXCITATION
 * are therefore taken as zero: seed_final_test's roll and pitch gains stay at +2.0 and -1.5 % (never
 * excited), while the correlations in C still carry a roll onto the yaw gain (three_axis flown spin
 * first ends -0.01, -0.04, +0.04 % off).
 * At a constant rate r the step keeps reading the references' slow errors as gain error: theta is
 * the error about n as the references see it, and a reference error epsilon about n that moves
 * (the loop follows it) puts -epsilon' / |Omega| into y; the gain error answers with
 * r K s / (s^2 + K s + r K) epsilon / |Omega|, r epsilon / |Omega| across the band from sqrt(r K) to
 * K, however long the rotation lasts. In three_axis's settled spin (n vertical, its heading the
 * magnetometer's) epsilon is the unlevelled magnetometer's heading error, tan(dip) = 2.0 times the
 * estimate's tilt error about magnetic north, and that tilt is the GPS reference's: its 0.05 m/s of
 * velocity noise over the 0.5 s window, 0.77 deg a fix, left the tilt 0.32 deg off (RMS of 1.5 s
 * means, seed 6; 0.015 deg without that noise) and the heading up to 1.1 deg, and a . delta wandered by 0.037 % RMS over the spin's last 15 s (seeds 0-8
 * and 15; 0.018 % with the GPS's velocity noise off, 0.010 % with the magnetometer's noise off
 * too, 0.009 % with every noise off; the gyro's and the accelerometer's noise and bias walks
 * changed nothing), so that the yaw gain ended the spin 0.149 % off on seed 6 (0.103 % on 8). Once a
 * has been measured long enough for the loop's transient to have died out, the step therefore
 * averages instead: C's downdate along a runs at r, a^T C a = e^(-r t) after t of measurement, and
 * the loop's envelope decays at K / 2 whenever r >= K / 4 (always: calibration_rate), so that after
 * SETTLED_DECAY loop time constants a^T C a = settled = e^(-2 SETTLED_DECAY r / K). Below it the
 * rate is r a^T C a / settled, with C downdated at that rate too: (a^T C a)' = -r (a^T C a)^2 /
 * settled, a rate of 1 / (t - t_settled + 1 / r), an average of y over the time since (least
 * squares for a constant), whose error from a bounded epsilon falls as 1 / t. A direction not
 * measured yet (a^T C a large) is learnt at the full rate, and so is one C has relaxed again.
 * Measured: three_axis's yaw gain ends the spin within 0.054 % (seeds 0-8 and 15, 0.069 % on seeds
 * 9-14 and 16-20, against 0.149 and 0.130 %), a . delta wanders by 0.024 % RMS instead of 0.037 %,
 * and the roll gain ends the roll within 0.035 % instead of 0.061 %; in the loops (r = 1 / tau =
 * 0.2/s against K / 4 = 0.055/s) settled is e^-14.5 and nothing changes; the flagship's roll gain
 * stays within 0.1 % from 8.3 s of rotation on instead of 23.2 s (its wander had left the band
 * again). Without the loop's time constant (settled = e^-4 whatever r / K) the loops' pitch gain,
 * still settling from its overshoot, ended 0.12 % off (seed 5).
 * (fastrot's addition, not in the seed or MatrixPilot.) */
static void calibrate_gains(DcmState *state, const DcmParams *p, const double omega_gyro[3],
                            double spin_rate, const double feedback[3], double rh, double settled,
                            int trusted) {
    double a[3], Ca[3];
    double along = 0.0;
    double largest = 0.0; /* the largest |a . delta| the gains can still be off by */
    for (int i = 0; i < 3; ++i) {
        const double axis = omega_gyro[i] / spin_rate;
        a[i] = axis * axis;
        along += axis * feedback[i];
        const double possible = p->gyroGainLimit * sqrt(fmax(state->gainCovariance[i][i], 0.0));
        largest += a[i] * fmax(possible, MIN_GATED_GAIN_ERROR);
    }
    /* The cross-axis terms add n^T X n to the error along n. That is theirs (read_compensation),
     * not the gains': it is added back, so that the gains read what they would with the gains
     * alone. Otherwise what a roll's compensation learnt of the air's direction (see there) would
     * move the gains a later rotation about a tilted axis calibrates. */
    double y = along / spin_rate;
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j)
            if (j != i) y += omega_gyro[i] * state->gyroCross[i][j] * omega_gyro[j] / (spin_rate * spin_rate);
    }
    /* Only while the proportional loop has caught up with the gyro. P along n is K theta (K =
     * boost kp), theta the error about n the references see, and in the loop's steady state
     * theta = |Omega| a . delta / K: the attitude error grows at |Omega| a . delta and the loop
     * removes K theta (and the calibration's critically damped loop, calibration_rate, does not
     * overshoot that). So |y| = K |theta| / |Omega| is at most what the gains can still be off by
     * along a, sum a_i |delta_i|, with axis i's gain within gyroGainLimit sqrt(C_ii) (C = I: the
     * clamp; a gain a rotation has pinned, C_ii -> 0, within little), and never less than
     * MIN_GATED_GAIN_ERROR. An error about n beyond |Omega| (that bound) / K is not the gyro's
     * but the references' (an accelerometer in a tumble, a heading the tumble has thrown off) or
     * one left from before the rotation that the loop is still removing; it is not taken, neither
     * into the gains nor into C. With the variable gain, |Omega| / K = gainBoostStart / kp
     * (5.8 rad): the bound on theta is 33 deg for a gyro never calibrated (C = I), 17 deg per 5 %.
     * three_axis's spin entry (a = (0.79, 0.01, 0.20), roll and pitch gains pinned by the roll
     * and the loops, yaw not) is bounded at 4.4 % (15 deg), where y read -13..+9 % with
     * a . delta about +1 %: it had moved the pinned roll gain by -0.15..-0.19 % and left the yaw
     * gain 0.12-0.18 % off; gated, the roll gain moves by at most 0.02-0.04 % and the yaw gain
     * ends the spin within 0.015 % (seeds 15, 0-4). In a settled spin (a = (0.45, 0.01, 0.55))
     * the bound is 6.9 % and |y| reads up to 4 %. Only with a trusted reference, the whole of P:
     * the magnetometer-only fallback corrects only the heading part of the error, so the loop's
     * steady state is not K theta along n, and there y swings by +/-15 % at a rotation's rate
     * about a 5 % gain error (test_mag_levelling's roll about an axis 30 deg from the vertical:
     * gated, its gain went the wrong way for the first 10 s); its steps are not recorded in C. */
    if (trusted && fabs(y) > largest) return;
    /* A weight below MIN_GAIN_EXCITATION is taken as zero: the measurement is of the axes the
     * rotation excites (their combination a . delta), and C carries it on to the others only
     * through what earlier rotations correlated them with. */
    for (int i = 0; i < 3; ++i)
        if (a[i] < MIN_GAIN_EXCITATION) a[i] = 0.0;
    times(state->gainCovariance, a, Ca);
    const double aCa = dot3(a, Ca); /* > 0: C is positive definite, and some a_i >= 1/3 */
    /* Once a has been measured long enough (a^T C a below `settled`, see the comment above), the
     * step and C's downdate both slow in proportion to a^T C a: an average of y over the time since. */
    if (trusted && aCa < settled) rh *= aCa / settled;
    for (int i = 0; i < 3; ++i) {
        state->gyroGain[i] = clamp(state->gyroGain[i] + rh * Ca[i] * y / aCa, 1.0 - p->gyroGainLimit,
                                   1.0 + p->gyroGainLimit);
    }
    if (!trusted) return;
    /* a rank-one downdate by at most half of C a a^T C / a^T C a: C stays positive definite */
    const double downdate = fmin(rh, 0.5) / aCa;
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) state->gainCovariance[i][j] -= downdate * Ca[i] * Ca[j];
    }
}

/* The seed's Eq. 7 as written (gyroCalibrationAxial off): the proportional feedback P taken for the
 * gyro error, n_i P_i / |Omega| is axis i's gain error, integrated at rate r. */
static void calibrate_gains_per_axis(DcmState *state, const DcmParams *p, const double omega_gyro[3],
                                     double spin_rate, const double feedback[3], double rh) {
    for (int i = 0; i < 3; ++i) {
        const double gain_error = omega_gyro[i] / spin_rate * feedback[i] / spin_rate;
        state->gyroGain[i] = clamp(state->gyroGain[i] + rh * gain_error, 1.0 - p->gyroGainLimit,
                                   1.0 + p->gyroGainLimit);
    }
}

/* What a rotation told the calibration fades over GAIN_MEMORY_TIME: C relaxes towards I, so a
 * combination measured long ago is learnt again like a new one. */
static void age_gain_information(DcmState *state, double h) {
    const double fade = fmin(h / GAIN_MEMORY_TIME, 1.0);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j)
            state->gainCovariance[i][j] += fade * ((i == j ? 1.0 : 0.0) - state->gainCovariance[i][j]);
    }
}

/* Eq. 7 beyond the diagonal: the gyro's cross-axis terms, and a body-fixed accelerometer offset b
 * (the power-up tilt: the offsets zeroed while the board sat tilted). E = (I + X) D M - I is the
 * correction's error (M the gyro's sensitivity matrix), so the corrected gyro is off by E Omega.
 * In a sustained rotation about n, E n is seen twice, fixed in body axes and in proportion to the
 * rate:
 *  - in the centripetal compensation: Omega x (V, 0, 0) is off by (E Omega) x (V, 0, 0), so the
 *    compensated accelerometer's y and z readings, less the gravity the estimate expects there,
 *    are b + V e_x x (E Omega) (read_compensation). At 10 rad/s and 50 m/s a 2 % cross-axis term
 *    is 10 m/s^2, a "down" 45 deg off that turns with the aircraft: the down vectors scatter over
 *    a revolution and the reference falls back to the GPS. The air's own direction off body x
 *    (angle of attack, sideslip) reads the same way, Omega x V (0, beta, alpha), and is learnt
 *    with E: that keeps the compensation right, and the gains do not read it (calibrate_gains);
 *  - in the feedback across n: the loop holds the part of E n across n as a standing attitude error
 *    theta, with theta' = -e - P - Omega x theta (P = K theta), so that steady,
 *    e = -(P + Omega x theta_ref), theta_ref = e_rp + e_yaw the error the references see; b adds
 *    (d . n) n x b / |f| to theta_ref fixed in body axes (d the measured down, |f| the compensated
 *    specific force; the part of d x b / |f| that turns with d is fixed in earth axes, where the
 *    loop follows it), so -(P + Omega x theta_ref) / |Omega| = E n + (d . n) b / |f| across n
 *    (read_across_axis).
 * From one rotation axis the feedback tells only E n + (d . n) b / |f|, and from any number of axes a
 * rotation of the gyro triad against the accelerometer's would stay unknown; the compensation
 * weighs E by |Omega| V against b by 1, and so tells them apart. On a bench (no airspeed) only the
 * feedback reads, and the gyro triad is aligned with the accelerometer's. Both readings are steps of one
 * recursive least-squares estimate of the six cross-axis terms and the three offsets, each in
 * units of its power-up tolerance (C = I before any rotation), scaled as calibrate_gains' (each
 * reading's residual answers at the calibration rate r, C downdated at the same rate), so that
 * what a rotation cannot tell apart is shared in proportion to those tolerances and a later
 * rotation about another axis adds its own column to what C remembers; C fades over
 * GAIN_MEMORY_TIME. A reading larger than the remaining tolerances could explain is not taken (a
 * spin's angle of attack puts |Omega| V sin(alpha) into the compensation; a loop that has not
 * caught up puts its transient into the feedback). (fastrot's addition, not in the seed or
 * MatrixPilot.) */

/* The cross-axis terms extend the axial calibration (calibrate_gains), which leaves the feedback
 * across the axis to them; the seed's n_i P_i reads that feedback as gain error already. */
static int cross_axis_on(const DcmParams *p) { return p->gyroCalibrationCrossAxis && p->gyroCalibrationAxial; }

/* How many of the unknowns are estimated: the six cross-axis terms, and the offsets when asked
 * (until then their part of C stays I and uncorrelated, so leaving it out changes nothing). */
static int cross_axis_unknowns(const DcmParams *p) { return p->accelOffsetEstimation ? 9 : 6; }

/* One scalar reading y = h . (normalised unknowns) of the residual: a step of r h along C h. */
static void cross_axis_step(DcmState *state, const DcmParams *p, const double hv[9], double y, double rh) {
    const int count = cross_axis_unknowns(p);
    double Ch[9] = {0.0};
    double hCh = 0.0;
    for (int a = 0; a < count; ++a) {
        for (int b = 0; b < count; ++b) Ch[a] += state->crossCovariance[a][b] * hv[b];
        hCh += hv[a] * Ch[a];
    }
    if (!(hCh > MIN_CROSS_AXIS_SENSITIVITY)) return;
    const double step = rh * y / hCh;
    int m = 0;
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) {
            if (j == i) continue;
            state->gyroCross[i][j] = clamp(state->gyroCross[i][j] - step * CROSS_AXIS_TOLERANCE * Ch[m],
                                           -p->gyroGainLimit, p->gyroGainLimit);
            ++m;
        }
    }
    for (int i = 0; i < 3; ++i) {
        state->accelOffset[i] = clamp(state->accelOffset[i] + step * ACCEL_OFFSET_TOLERANCE * Ch[6 + i],
                                      -ACCEL_OFFSET_LIMIT, ACCEL_OFFSET_LIMIT);
    }
    /* C stays symmetric: each pair is computed once */
    const double downdate = fmin(rh, 0.5) / hCh;
    for (int a = 0; a < count; ++a) {
        for (int b = a; b < count; ++b) {
            state->crossCovariance[a][b] -= downdate * Ch[a] * Ch[b];
            state->crossCovariance[b][a] = state->crossCovariance[a][b];
        }
    }
}

/* The spread of each unknown, sqrt(C_aa), for the gate. */
static void cross_axis_spread(const DcmState *state, const DcmParams *p, double spread[9]) {
    for (int a = 0; a < 9; ++a)
        spread[a] = a < cross_axis_unknowns(p) ? sqrt(fmax(state->crossCovariance[a][a], 0.0)) : 0.0;
}

/* The largest |h . s| the unknowns can still give, each within CROSS_AXIS_GATE spreads: the gate. */
static double cross_axis_bound(const double spread[9], const double hv[9]) {
    double bound = 0.0;
    for (int a = 0; a < 9; ++a) bound += fabs(hv[a]) * spread[a];
    return CROSS_AXIS_GATE * bound;
}

/* The compensated accelerometer's y and z against the gravity the estimate expects:
 * b + V e_x x (E Omega), over |Omega| V. */
static void read_compensation(DcmState *state, const DcmParams *p, const double omega_gyro[3],
                              double spin_rate, double airspeed, const double down[3], double force,
                              double rh) {
    const double lever = spin_rate * airspeed;
    if (!(lever > 0.0)) return;
    const double cross_scale = cross_axis_on(p) ? CROSS_AXIS_TOLERANCE : 0.0;
    const double offset_scale = p->accelOffsetEstimation ? ACCEL_OFFSET_TOLERANCE / lever : 0.0;
    double n[3];
    for (int i = 0; i < 3; ++i) n[i] = omega_gyro[i] / spin_rate;
    for (int row = 1; row < 3; ++row) {
        /* row y: b_y - V (E Omega)_z; row z: b_z + V (E Omega)_y */
        const int other = row == 1 ? 2 : 1;
        const double sign = row == 1 ? -1.0 : 1.0;
        double hv[9] = {0.0};
        int m = 0;
        for (int i = 0; i < 3; ++i) {
            for (int j = 0; j < 3; ++j) {
                if (j == i) continue;
                if (i == other) hv[m] = sign * cross_scale * n[j];
                ++m;
            }
        }
        hv[6 + row] = offset_scale;
        const double y = (-force * down[row] + STANDARD_GRAVITY * state->R[2][row]) / lever;
        double spread[9];
        cross_axis_spread(state, p, spread);
        if (fabs(y) > cross_axis_bound(spread, hv)) continue;
        cross_axis_step(state, p, hv, y, rh);
    }
}

/* 1 once the gains along the rotation axis have been measured long enough to average
 * (calibrate_gains' a^T C a below `settled`): only then has the loop caught up with the rotation,
 * and the feedback across the axis is the standing error read_across_axis reads, not the
 * transient of the gains' own calibration. */
static int along_axis_settled(const DcmState *state, const double omega_gyro[3], double spin_rate,
                              double settled) {
    double a[3], aCa = 0.0;
    for (int i = 0; i < 3; ++i) a[i] = omega_gyro[i] * omega_gyro[i] / (spin_rate * spin_rate);
    for (int i = 0; i < 3; ++i) aCa += a[i] * dot3(state->gainCovariance[i], a);
    return aCa < settled;
}

/* The feedback across n: -(P + Omega x theta_ref) / |Omega| = E n + (d . n) b / |f|. */
static void read_across_axis(DcmState *state, const DcmParams *p, const double omega_gyro[3],
                             double spin_rate, const double feedback[3], const double theta_ref[3],
                             const double down[3], double force, double rh) {
    /* the steady state above is linear in theta: a larger error is a transient the loop is still
     * removing (a gain not calibrated yet), not a standing one */
    if (norm3(theta_ref) > MAX_ACROSS_AXIS_ERROR) return;
    double n[3], z[3], turned[3];
    for (int i = 0; i < 3; ++i) n[i] = omega_gyro[i] / spin_rate;
    cross3(omega_gyro, theta_ref, turned);
    for (int i = 0; i < 3; ++i) z[i] = -(feedback[i] + turned[i]) / spin_rate;
    /* two unit vectors across n */
    double u[2][3];
    const int k = fabs(n[0]) < 0.6 ? 0 : (fabs(n[1]) < 0.6 ? 1 : 2);
    const double e_k[3] = {k == 0, k == 1, k == 2};
    cross3(n, e_k, u[0]);
    scale3(u[0], 1.0 / norm3(u[0]));
    cross3(n, u[0], u[1]);
    const double cross_scale = cross_axis_on(p) ? CROSS_AXIS_TOLERANCE : 0.0;
    const double offset_scale = p->accelOffsetEstimation ? ACCEL_OFFSET_TOLERANCE / force : 0.0;
    const double d_n = dot3(down, n);
    double spread[9];
    cross_axis_spread(state, p, spread);
    for (int row = 0; row < 2; ++row) {
        const double *w = u[row];
        /* E_ij (i != j) enters w . z as w_i n_j, b as (d . n) w . b / |f| */
        double hv[9];
        int m = 0;
        for (int i = 0; i < 3; ++i) {
            for (int j = 0; j < 3; ++j)
                if (j != i) hv[m++] = cross_scale * w[i] * n[j];
        }
        for (int i = 0; i < 3; ++i) hv[6 + i] = offset_scale * d_n * w[i];
        const double y = dot3(w, z);
        if (fabs(y) > cross_axis_bound(spread, hv)) continue;
        cross_axis_step(state, p, hv, y, rh);
    }
}

/* The cross-axis terms' and offsets' C fades like the gains' (age_gain_information). */
static void age_cross_axis_information(DcmState *state, const DcmParams *p, double h) {
    const double fade = fmin(h / GAIN_MEMORY_TIME, 1.0);
    const int count = cross_axis_unknowns(p);
    for (int a = 0; a < count; ++a) {
        for (int b = 0; b < count; ++b)
            state->crossCovariance[a][b] += fade * ((a == b ? 1.0 : 0.0) - state->crossCovariance[a][b]);
    }
}

/* ------------------------------------------------------------------------------------------ */
/* The step.                                                                                   */

DcmStatus dcm_step(DcmState *state, const DcmParams *p, const DcmInputs *in, double h) {
    if (state == NULL || p == NULL || in == NULL || dcm_invalid_parameter(p) != NULL)
        return DCM_ERROR_BAD_ARGUMENT;
    if (!(isfinite(h) && h > 0.0 && h <= MAX_STEP)) return DCM_ERROR_BAD_STEP;
    DcmOutputs *out = &state->out;

    /* A rejected sample holds attitude, gains and integrators; only the clock advances, so that
     * the latency compensation keeps measuring real time. */
    if (dcm_invalid_input(in) != NULL) {
        ++out->rejectedSamples;
        state->time += h;
        return DCM_WARNING_REJECTED;
    }

    /* Spin rate from the gain-corrected gyro alone (MatrixPilot does the same). */
    double omega_gyro[3];
    correct_gyro(state, in->gyro, omega_gyro);
    const double spin_rate = norm3(omega_gyro);
    /* The accelerometer with its estimated offset taken off, for every use below. */
    DcmInputs sample = *in;
    for (int i = 0; i < 3; ++i) sample.accel[i] -= state->accelOffset[i];
    in = &sample;

    const int new_mag_sample = !state->haveMagCount || in->magCount != state->lastMagCount;
    state->lastMagCount = in->magCount;
    state->haveMagCount = 1;
    const int new_gps_fix = in->gpsCount != state->lastGpsCount;
    state->lastGpsCount = in->gpsCount;
    if (!state->initialised) {
        /* Until an accelerometer sample gives "down" there is nothing to integrate from: the
         * estimate stays at the identity. */
        if (!initialise(state, p, in, omega_gyro)) {
            state->time += h;
            return DCM_OK;
        }
    } else if (new_mag_sample && !state->headingInitialised) {
        set_heading(state, p, in, omega_gyro);
    }
    history_push(state);

    /* Variable proportional gain: x1 below gainBoostStart, rising linearly with the spin rate up
     * to gainBoostEnd / gainBoostStart (x10 for 50 -> 500 deg/s). */
    double boost = 1.0;
    if (p->variableGain) {
        const double max_boost = fmax(p->gainBoostEnd / p->gainBoostStart, 1.0);
        boost = clamp(spin_rate / p->gainBoostStart, 1.0, max_boost);
    }
    const int frozen = p->dizzyProof && spin_rate > p->spinRateLimit;
    const int calibrating = p->gyroCalibration && spin_rate > p->gyroCalibrationMinRate;

    /* Roll-pitch error e_rp = d_meas x d_est (Eq. 1's feedback term, with d_est = R's bottom
     * row, the seed's rmat[6..8]). */
    double e_rp[3] = {0.0, 0.0, 0.0};
    double down_measured[3], force = 0.0;
    track_forward_acceleration(state, p, in, h);
    if (new_gps_fix) take_gps_fix(state, p, in);
    /* The GPS reference stands in for a scattered accelerometer (take_gps_fix), and, while Eq. 7
     * calibrates, for one whose "down" is mostly the centripetal model's (model_dominated): there
     * the model's error would be read as gyro error. Outside calibration the accelerometer keeps
     * the attitude: in the rolling dive's 2-4 g pull-out (30 deg/s) the GPS reference raised the
     * error in the 10 s after the roll from 1.64 to 2.07 deg (seed 2; above the 2.0 deg bound on 6
     * of seeds 1-8). */
    const int accel_off = state->accelScattered ||
                          (calibrating && model_dominated(p, in, omega_gyro, boost));
    const int gps_reference = p->gpsAiding && state->haveGpsError && accel_off &&
                              state->time - state->gpsErrorTime <= GPS_REFERENCE_LIFETIME;
    if (gps_reference) times_transposed(state->R, state->gpsErrorEarth, e_rp); /* in body axes */
    const int have_down = measured_down(state, in, omega_gyro, down_measured, &force);
    if (have_down) {
        if (!gps_reference) cross3(down_measured, state->R[2], e_rp);
        double down_earth[3];
        times(state->R, down_measured, down_earth);
        for (int i = 0; i < 3; ++i) state->downEarthTotal[i] += down_earth[i];
    }

    /* Heading error: recomputed at each new magnetometer sample and held (as a sine about the
     * earth vertical) until the next one, as MatrixPilot does. A zero or vertical field clears
     * it: no yaw correction until a usable sample arrives. */
    if (new_mag_sample) {
        double sine_error;
        double down_earth[3];
        const double agreement = revolution_down(state, spin_rate, down_earth);
        state->accelScattered = agreement >= 0.0 && agreement < MIN_ACCEL_AGREEMENT;
        /* Levelled only with an accelerometer whose errors cancelled over a revolution: below
         * that rate nothing cancels (and the estimate's own tilt error is small, seed Eq. 3);
         * with scattered down vectors levelling would steer the heading by their error (a spin's
         * heading error rose from 20 to 27 deg with a bound of 0.5 instead of 0.8). */
        const int level = p->magLevelFromAccel && agreement >= MIN_ACCEL_AGREEMENT;
        const int usable = heading_error(state, p, in, omega_gyro, level ? down_earth : NULL, &sine_error);
        state->yawErrorEarth = usable ? sine_error : 0.0;
    }
    /* About the earth vertical, in body axes: R^T (0, 0, e) = e * (R's bottom row). */
    double e_yaw[3];
    for (int i = 0; i < 3; ++i) e_yaw[i] = state->yawErrorEarth * state->R[2][i];

    /* PI drift compensation. The rotation over the step: what the gyro reports plus the
     * feedback, theta = (Omega + omega_P + omega_I) h, with the gains and integrators as they
     * stand at the sample. */
    double omega_P[3], theta[3];
    gyro_angle(state, in, h, theta);
    for (int i = 0; i < 3; ++i) {
        omega_P[i] = boost * (p->kpRollPitch * e_rp[i] + p->kpYaw * e_yaw[i]);
        theta[i] += (omega_P[i] + state->omegaI[i]) * h;
    }
    /* Dizzy-proof: above spinRateLimit the drift controller cannot lock onto the rotating error
     * (Eq. 5, 6), so the integrators hold instead of precessing. They keep holding for one time
     * constant of the proportional loop (1 / kp, the slower of the two) after the rotation has
     * slowed, while that loop removes the error the rotation left: that error is the rotation's
     * (gain and reference errors), not a drift, and integrated it is learnt as one. Measured in
     * three_axis, where each loop was dived out of with a 5-10 deg error: the pitch drift estimate
     * rose from 0.05 to 0.56 deg/s over five loops (the gyro's bias walks 0.002 deg/s/sqrt(s)),
     * and at the loops' 73 deg/s Eq. 7 took that for 0.8 % of gain error; with the hold the pitch
     * gain ends 0.00 % off instead of -0.67 %. */
    if (frozen) {
        const double kp = fmin(p->kpRollPitch, p->kpYaw);
        state->integratorsHeldUntil = state->time + (kp > 0.0 ? 1.0 / kp : 0.0);
    }
    const int held = frozen || (p->dizzyProof && state->time < state->integratorsHeldUntil);
    if (!held) {
        for (int i = 0; i < 3; ++i)
            state->omegaI[i] += h * (p->kiRollPitch * e_rp[i] + p->kiYaw * e_yaw[i]);
    }

    /* Gyro gain calibration, Eq. 7 (calibrate_gains). Its feedback has to come from a right
     * reference: while the accelerometer's down vectors scatter over a revolution
     * (revolution_down, judged at each magnetometer sample) only the magnetometer's part of P is
     * used. In a spin at 45 deg angle of attack the whole of P drove the yaw gain onto its -10 %
     * clamp and the roll gain the wrong way; the magnetometer's part alone, about the vertical
     * spin axis, calibrates the yaw gain to 0.2 % (three_axis). With the GPS reference in use, P
     * is the whole of it again. */
    age_gain_information(state, h);
    age_cross_axis_information(state, p, h);
    if (calibrating) {
        const int magnetometer_only = state->accelScattered && !gps_reference;
        double feedback[3];
        for (int i = 0; i < 3; ++i) feedback[i] = magnetometer_only ? boost * p->kpYaw * e_yaw[i] : omega_P[i];
        const double rate = calibration_rate(p, boost);
        /* a^T C a once a has been measured for SETTLED_DECAY of the loop's time constants 2 / K
         * (calibrate_gains): C's downdate along a runs at the calibration rate. */
        const double loop_gain = boost * fmin(p->kpRollPitch, p->kpYaw);
        const double settled = loop_gain > 0.0 ? exp(-2.0 * SETTLED_DECAY * rate / loop_gain) : 0.0;
        if (p->gyroCalibrationAxial) {
            calibrate_gains(state, p, omega_gyro, spin_rate, feedback, rate * h, settled,
                            !magnetometer_only);
        } else {
            calibrate_gains_per_axis(state, p, omega_gyro, spin_rate, feedback, rate * h);
        }
        /* The cross-axis terms and the accelerometer's offset (read_compensation,
         * read_across_axis): the feedback only with the accelerometer's own reference (the GPS
         * reference is too old for an error that turns with the aircraft, the magnetometer's alone
         * sees only the heading). */
        if ((cross_axis_on(p) || p->accelOffsetEstimation) && have_down) {
            read_compensation(state, p, omega_gyro, spin_rate, in->airspeed, down_measured, force,
                              rate * h);
            if (!state->accelScattered && !gps_reference &&
                along_axis_settled(state, omega_gyro, spin_rate, settled)) {
                double theta_ref[3];
                for (int i = 0; i < 3; ++i) theta_ref[i] = e_rp[i] + e_yaw[i];
                read_across_axis(state, p, omega_gyro, spin_rate, omega_P, theta_ref, down_measured,
                                 force, rate * h);
            }
        }
    }

    /* The GPS reference's integral of R accel over the step (take_gps_fix), with the attitude at
     * the sample. */
    double force_earth[3];
    times(state->R, in->accel, force_earth);
    for (int i = 0; i < 3; ++i) state->forceEarthTotal[i] += h * force_earth[i];

    /* Rotation update R <- R U(theta). */
    double U[3][3];
    switch (p->rotationUpdate) {
    case DCM_UPDATE_FIRST_ORDER: /* Eq. 8: tan(dtheta) ~ dtheta, underestimates the rotation */
        update_matrix(theta, 1.0, 0.0, U);
        break;
    case DCM_UPDATE_BOOSTED: /* Eq. 9: tan(dtheta)/dtheta ~ 1 + dtheta^2/3 */
        scale3(theta, 1.0 + dot3(theta, theta) / 3.0);
        update_matrix(theta, 1.0, 0.0, U);
        break;
    default:
        rotation_exp(theta, U);
        break;
    }
    matmul3(state->R, U, state->R);
    renormalise(state->R);
    state->time += h;

    memcpy(out->feedback, omega_P, sizeof out->feedback);
    out->spinRate = spin_rate;
    out->gainBoost = boost;
    out->integratorsFrozen = held;
    out->calibrating = calibrating;
    out->errorRollPitch = norm3(e_rp);
    out->errorYaw = fabs(state->yawErrorEarth);
    write_attitude_outputs(state);
    return DCM_OK;
}
