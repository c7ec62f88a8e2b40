/*
 * The per-sample arithmetic of fastrot's sensor model (fastrot/sensors.py documents the models,
 * their error figures and where those come from; this file only evaluates them).
 *
 * The co-simulation samples the sensors at every IMU step; in Python that cost 8 us a sample, a
 * quarter of the flagship's loop. fastrot.sensors.SensorModel keeps everything that happens once
 * (the configuration, the chip's drawn errors, the power-up calibration) and the noise streams,
 * which it draws from NumPy a block at a time into the buffers named here; fastrot_sensor_sample
 * consumes them, one row per sample, in the order the Python model did, so the samples are the
 * ones it gave.
 *
 * Plain C99 on doubles, operations in the order of fastrot/sensors.py's formulas (built without
 * floating-point contraction: -std=c99 keeps each product rounded, as Python's floats are).
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define EXPORT __attribute__((visibility("default")))

/* M x + bias + noise, clipped to +-range and rounded to the nearest LSB (lsb 0: not rounded). */
typedef struct {
    double matrix[9]; /* row-major */
    double bias[3];   /* what the chip adds: its offset less the power-up calibration's, plus the walk */
    double range;
    double lsb;
} Triaxial;

/* Deliveries every `period` from the first sample on: due at the IMU step that reaches the next
 * scheduled instant, at most once per step (instants missed by a slower IMU are skipped). */
typedef struct {
    double period;
    double firstTime;
    int64_t started;
    int64_t nextIndex;
} Schedule;

/* A block of noise rows, `width` standard deviations each, drawn by Python. */
typedef struct {
    const double *rows;
    int64_t count; /* rows in the block */
    int64_t next;  /* the next row to use; count: the block is used up */
} NoiseBlock;

/* fastrot.sensors._SensorState mirrors this struct field by field (fastrot_sensor_model_size
 * checks the two agree). */
typedef struct {
    Triaxial gyro, accel, mag;
    double imuPosition[3];
    int64_t hasLeverArm;
    double airspeedThreshold;
    double magLatency;
    double earthField[3]; /* NED, uT */
    double gpsLatency;
    int64_t hasGps;
    double gpsPositionSigma[3]; /* m, NED: the position error's standard deviation */
    double gpsPositionDecay;    /* its correlation from one fix to the next, exp(-period / time) */
    Schedule magSchedule, gpsSchedule;
    /* where the sampled quantities sit in fastrot.plant.Truth.values */
    int64_t truthDcm, truthRate, truthAngularAccel, truthForce, truthAirspeed, truthVelocity;
    int64_t truthLatitude, truthLongitude, truthAltitude;
    /* noise: gyro noise (3), gyro walk (3), accel noise (3), accel walk (3), airspeed noise (1) per
     * IMU step; mag noise (3) per magnetometer sample; GPS velocity noise (3) and standard normals
     * for the position error (3) per fix */
    NoiseBlock imuNoise, magNoise, gpsNoise, gpsPositionNoise;
    /* the truth's history, for the latencies: a ring of `historySize` steps */
    double *historyTime;
    double *historyDcm;      /* 9 per step */
    double *historyVelocity; /* 3 per step */
    double *historyPosition; /* 3 per step: latitude, longitude (rad), altitude (m) */
    int64_t historySize, historyHead, historyCount;
    double lastTime;
    int64_t magCount, gpsCount;
    double gpsPositionError[3]; /* m, NED, at the last fix */
    double gpsPosition[3];      /* the last fix's latitude, longitude (rad) and altitude (m) */
} SensorModel;

/* fastrot_sensor_sample's results: 0, or these bits for noise blocks used up (refill before the
 * next sample), or a negative error. */
#define NEED_IMU_NOISE 1
#define NEED_MAG_NOISE 2
#define NEED_GPS_NOISE 4
#define NEED_GPS_POSITION_NOISE 8
#define ERROR_TIME_ORDER (-1)     /* the sample time does not increase */
#define ERROR_HISTORY_SHORT (-2)  /* a latency reaches back beyond the remembered steps */
#define ERROR_NO_NOISE (-3)       /* a noise block was used up and not refilled */

/* Sample outputs: gyro (3), accel (3), mag (3), airspeed, GPS velocity (3), the estimator FMU's
 * input order (fastrot.sensors.SensorSample). */
#define OUT_GYRO 0
#define OUT_ACCEL 3
#define OUT_MAG 6
#define OUT_AIRSPEED 9
#define OUT_GPS 10

/* The position error's metres become angles on a sphere of the mean earth radius: for errors of
 * metres the ellipsoid's radii would change them by less than 1 %. */
#define EARTH_RADIUS 6371008.8 /* m, IUGG mean radius */

EXPORT size_t fastrot_sensor_model_size(void) { return sizeof(SensorModel); }

static double clip(double value, double high) {
    return value > high ? high : (value < -high ? -high : value);
}

static void measure(const Triaxial *sensor, double x, double y, double z, const double noise[3],
                    double out[3]) {
    const double *m = sensor->matrix, *b = sensor->bias;
    double o[3];
    o[0] = clip(m[0] * x + m[1] * y + m[2] * z + b[0] + noise[0], sensor->range);
    o[1] = clip(m[3] * x + m[4] * y + m[5] * z + b[1] + noise[1], sensor->range);
    o[2] = clip(m[6] * x + m[7] * y + m[8] * z + b[2] + noise[2], sensor->range);
    for (int i = 0; i < 3; ++i) {
        /* nearbyint rounds half to even, as Python's round */
        out[i] = sensor->lsb > 0.0 ? nearbyint(o[i] / sensor->lsb) * sensor->lsb : o[i];
    }
}

static int schedule_due(Schedule *schedule, double time) {
    if (!schedule->started) {
        schedule->firstTime = time;
        schedule->started = 1;
    }
    if (time < schedule->firstTime + (double)schedule->nextIndex * schedule->period - 1e-9) return 0;
    schedule->nextIndex = (int64_t)floor((time - schedule->firstTime) / schedule->period + 1e-9) + 1;
    return 1;
}

/* The next row of a block; the block's bit in *need once it is used up. */
static const double *next_noise(NoiseBlock *block, int width, int bit, int *need) {
    const double *row = block->rows + block->next * width;
    if (++block->next == block->count) *need |= bit;
    return row;
}

/* The remembered steps either side of `time`: older and newer index, and the fraction of the way
 * from the older to the newer; one step twice and fraction 0 at or beyond either end of a history
 * that reaches back to the first truth. Returns 0 if `time` is older than the history. */
static int bracket(const SensorModel *model, double time, int64_t *older, int64_t *newer,
                   double *fraction) {
    int64_t index = model->historyHead;
    *newer = index;
    *older = index;
    *fraction = 0.0;
    if (time >= model->historyTime[index]) return 1;
    for (int64_t step = 0; step < model->historyCount - 1; ++step) {
        index = index > 0 ? index - 1 : model->historySize - 1;
        if (model->historyTime[index] <= time) {
            *older = index;
            *fraction = (time - model->historyTime[index]) /
                        (model->historyTime[*newer] - model->historyTime[index]);
            return 1;
        }
        *newer = index;
    }
    *older = *newer; /* before the first truth: hold the first one */
    return model->historyCount < model->historySize;
}

/* The rotation vector phi with exp([phi x]) = U (angle below pi). */
static void rotation_log(const double U[9], double phi[3]) {
    const double skew[3] = {U[7] - U[5], U[2] - U[6], U[3] - U[1]};
    const double sine2 = sqrt(skew[0] * skew[0] + skew[1] * skew[1] + skew[2] * skew[2]); /* 2 sin */
    const double angle = atan2(0.5 * sine2, 0.5 * (U[0] + U[4] + U[8] - 1.0));
    const double factor = sine2 < 1e-12 ? 0.5 : angle / sine2; /* angle ~ sin(angle) */
    for (int i = 0; i < 3; ++i) phi[i] = skew[i] * factor;
}

/* Rodrigues' formula. */
static void rotation_exp(const double v[3], double U[9]) {
    const double angle = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    const double K[9] = {0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0};
    const double a = angle < 1e-12 ? 1.0 : sin(angle) / angle;
    const double b = angle < 1e-12 ? 0.0 : (1.0 - cos(angle)) / (angle * angle);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) {
            const double K2 = K[3 * i] * K[j] + K[3 * i + 1] * K[3 + j] + K[3 * i + 2] * K[6 + j];
            U[3 * i + j] = (i == j ? 1.0 : 0.0) + a * K[3 * i + j] + b * K2;
        }
    }
}

/* The truth attitude at `time` (body -> NED, row-major), interpolated on the rotation group at
 * constant body rate between the remembered steps either side. Returns 0 if `time` is older than
 * the history. */
EXPORT int fastrot_sensor_attitude_at(const SensorModel *model, double time, double R[9]) {
    int64_t older, newer;
    double fraction;
    if (!bracket(model, time, &older, &newer, &fraction)) return 0;
    const double *first = model->historyDcm + 9 * older, *second = model->historyDcm + 9 * newer;
    if (older == newer) {
        for (int i = 0; i < 9; ++i) R[i] = second[i];
        return 1;
    }
    double relative[9], phi[3], U[9];
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) /* first^T second */
            relative[3 * i + j] = first[i] * second[j] + first[3 + i] * second[3 + j] + first[6 + i] * second[6 + j];
    }
    rotation_log(relative, phi);
    for (int i = 0; i < 3; ++i) phi[i] *= fraction;
    rotation_exp(phi, U);
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j)
            R[3 * i + j] = first[3 * i] * U[j] + first[3 * i + 1] * U[3 + j] + first[3 * i + 2] * U[6 + j];
    }
    return 1;
}

/* A 3-wide history table (velocity, position) at `time`, interpolated linearly between the
 * remembered steps. Returns 0 if `time` is older than the history. */
static int linear_at(const SensorModel *model, const double *table, double time, double value[3]) {
    int64_t older, newer;
    double fraction;
    if (!bracket(model, time, &older, &newer, &fraction)) return 0;
    const double *a = table + 3 * older, *b = table + 3 * newer;
    for (int i = 0; i < 3; ++i) value[i] = a[i] + fraction * (b[i] - a[i]);
    return 1;
}

/* The truth velocity (NED) at `time`. Returns 0 if `time` is older than the history. */
EXPORT int fastrot_sensor_velocity_at(const SensorModel *model, double time, double velocity[3]) {
    return linear_at(model, model->historyVelocity, time, velocity);
}

/* The receiver's position fix at `time`: the truth's at time - latency plus the position error, a
 * first-order Gauss-Markov process in NED metres (stationary from the first fix on). */
static int gps_position_fix(SensorModel *model, double time, const double normals[3]) {
    double truth[3];
    if (!linear_at(model, model->historyPosition, time - model->gpsLatency, truth)) return 0;
    double *error = model->gpsPositionError;
    const double decay = model->gpsCount == 0 ? 0.0 : model->gpsPositionDecay;
    const double innovation = sqrt(1.0 - decay * decay);
    for (int i = 0; i < 3; ++i) error[i] = decay * error[i] + innovation * model->gpsPositionSigma[i] * normals[i];
    model->gpsPosition[0] = truth[0] + error[0] / EARTH_RADIUS;
    model->gpsPosition[1] = truth[1] + error[1] / (EARTH_RADIUS * cos(truth[0]));
    model->gpsPosition[2] = truth[2] - error[2];
    return 1;
}

/* The readings at `time` from the truth buffer `truth` (fastrot.plant.Truth.values), written into
 * `out` (gyro, accel, mag, airspeed, GPS velocity), and the GPS's position fix into gpsPosition.
 * The magnetometer and GPS parts keep their last delivery between deliveries; magCount and
 * gpsCount count the deliveries. */
EXPORT int fastrot_sensor_sample(SensorModel *model, const double *truth, double time, double *out) {
    if (!(time > model->lastTime)) return ERROR_TIME_ORDER;
    /* a sample may take a row of every block: none may be used up (the caller refills them) */
    if (model->imuNoise.next >= model->imuNoise.count || model->magNoise.next >= model->magNoise.count ||
        model->gpsNoise.next >= model->gpsNoise.count || model->gpsPositionNoise.next >= model->gpsPositionNoise.count)
        return ERROR_NO_NOISE;
    model->lastTime = time;
    int need = 0;
    const double *n = next_noise(&model->imuNoise, 13, NEED_IMU_NOISE, &need);

    double *gyro_bias = model->gyro.bias;
    gyro_bias[0] += n[3];
    gyro_bias[1] += n[4];
    gyro_bias[2] += n[5];
    const double *rate = truth + model->truthRate;
    const double wx = rate[0], wy = rate[1], wz = rate[2];
    measure(&model->gyro, wx, wy, wz, n, out + OUT_GYRO);

    const double *force = truth + model->truthForce;
    double fx = force[0], fy = force[1], fz = force[2];
    if (model->hasLeverArm) {
        /* f_imu = f + w' x r + w x (w x r) */
        const double rx = model->imuPosition[0], ry = model->imuPosition[1], rz = model->imuPosition[2];
        const double *alpha = truth + model->truthAngularAccel;
        const double ax = alpha[0], ay = alpha[1], az = alpha[2];
        const double vx = wy * rz - wz * ry, vy = wz * rx - wx * rz, vz = wx * ry - wy * rx; /* w x r */
        fx += ay * rz - az * ry + wy * vz - wz * vy;
        fy += az * rx - ax * rz + wz * vx - wx * vz;
        fz += ax * ry - ay * rx + wx * vy - wy * vx;
    }
    double *accel_bias = model->accel.bias;
    accel_bias[0] += n[9];
    accel_bias[1] += n[10];
    accel_bias[2] += n[11];
    measure(&model->accel, fx, fy, fz, n + 6, out + OUT_ACCEL);

    int64_t head = model->historyHead + 1;
    if (head == model->historySize) head = 0;
    model->historyTime[head] = time;
    for (int i = 0; i < 9; ++i) model->historyDcm[9 * head + i] = truth[model->truthDcm + i];
    for (int i = 0; i < 3; ++i) model->historyVelocity[3 * head + i] = truth[model->truthVelocity + i];
    model->historyPosition[3 * head] = truth[model->truthLatitude];
    model->historyPosition[3 * head + 1] = truth[model->truthLongitude];
    model->historyPosition[3 * head + 2] = truth[model->truthAltitude];
    model->historyHead = head;
    if (model->historyCount < model->historySize) ++model->historyCount;

    if (schedule_due(&model->magSchedule, time)) {
        double R[9];
        if (!fastrot_sensor_attitude_at(model, time - model->magLatency, R)) return ERROR_HISTORY_SHORT;
        const double *m = model->earthField;
        const double bx = R[0] * m[0] + R[3] * m[1] + R[6] * m[2]; /* R^T m */
        const double by = R[1] * m[0] + R[4] * m[1] + R[7] * m[2];
        const double bz = R[2] * m[0] + R[5] * m[1] + R[8] * m[2];
        measure(&model->mag, bx, by, bz, next_noise(&model->magNoise, 3, NEED_MAG_NOISE, &need), out + OUT_MAG);
        ++model->magCount;
    }
    if (model->hasGps && schedule_due(&model->gpsSchedule, time)) {
        double velocity[3];
        if (!fastrot_sensor_velocity_at(model, time - model->gpsLatency, velocity)) return ERROR_HISTORY_SHORT;
        const double *noise = next_noise(&model->gpsNoise, 3, NEED_GPS_NOISE, &need);
        for (int i = 0; i < 3; ++i) out[OUT_GPS + i] = velocity[i] + noise[i];
        const double *normals = next_noise(&model->gpsPositionNoise, 3, NEED_GPS_POSITION_NOISE, &need);
        if (!gps_position_fix(model, time, normals)) return ERROR_HISTORY_SHORT;
        ++model->gpsCount;
    }

    const double speed = truth[model->truthAirspeed] + n[12];
    out[OUT_AIRSPEED] = speed >= model->airspeedThreshold ? speed : 0.0;
    return need;
}
