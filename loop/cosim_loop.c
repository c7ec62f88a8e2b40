/*
 * The co-simulation's IMU steps between two controller ticks, in C (fastrot.cosim.simulate drives
 * them and states the order of operations).
 *
 * Between ticks nothing in the loop needs Python: the plant integrates to the sample instant, the
 * sensors sample it, the estimator the controller flies on steps, and the step is recorded. Each
 * part is the one the Python objects use, called here through the function pointers and state
 * they hand over (fastrot.cosim._Steps fills this struct):
 *   the plant   loop/jsbsim_plant.c's fastrot_jsbsim_advance (NULL: a plant that Python advances
 *               itself, the turntable; the loop then samples and records one step at a time);
 *   the sensors sensors/sensor_model.c's fastrot_sensor_sample;
 *   the bank    fmu_src/fmi2_bank.c's fastrot_bank_step (the flown estimator's FMI calls);
 *   the recorder's tables (fastrot.cosim.Recorder), which the bank's record tables belong to.
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define EXPORT __attribute__((visibility("default")))

typedef int (*AdvanceFunction)(void *plant, double time, double *truth);
typedef int (*SampleFunction)(void *sensors, const double *truth, double time, double *out);
typedef int (*BankStepFunction)(const void *bank, size_t count, void *const components[], double times[],
                                int haveCounts[], int32_t lastCounts[][2], double *const outputs[],
                                double *const records[], size_t recordRow, const double sample[],
                                const int32_t counts[2], double h, int statuses[]);

#define MAX_COPIES 4      /* recorder channels copied per step: truth, controls, sensors */

/* Why a call stopped (0: it did all it was asked). */
#define STOP_PLANT 1   /* the plant stopped (plantStatus): the step was not sampled           */
#define STOP_SENSORS 2 /* sampleResult < 0: an error, the step was not sampled; > 0: sampled,
                          and a noise block is to be refilled before the next sample         */
#define STOP_BANK 3    /* the flown estimator refused the step (bankResult): not recorded    */
#define STOP_ROWS 4    /* the step is beyond the recorder's rows: nothing done               */

/* fastrot.cosim._CosimLoop mirrors this struct (fastrot_loop_size checks the two agree). */
typedef struct {
    AdvanceFunction advance;
    void *plant;
    double *truth;
    SampleFunction sample;
    void *sensors;
    double *sampleValues;
    const int64_t *magCount, *gpsCount; /* the sensor model's delivery counters */
    BankStepFunction bankStep;
    const void *bank;
    size_t count;
    void *const *components;
    double *times;
    int *haveCounts;
    int32_t (*lastCounts)[2];
    double *const *outputs;
    double *const *records;
    int *statuses;
    double h;           /* the IMU period: the estimator's step and the samples' spacing */
    int32_t counts[2];  /* this step's counters, as the bank hands them to the FMU */
    int64_t rows;       /* the recorder's rows (and the bank's record tables'): steps 0 .. rows - 1 */
    double *timeColumn;
    int16_t *phaseColumn;
    int64_t *magColumn, *gpsColumn;
    int64_t copyCount;
    const double *copySources[MAX_COPIES];
    double *copyTables[MAX_COPIES];
    int64_t copyWidths[MAX_COPIES];
    int64_t phaseIndex; /* recorded with each step; set by the caller at each tick */
    int64_t sampledStep;  /* the last step sampled */
    int64_t recordedRows; /* steps recorded: rows 0 .. recordedRows - 1 */
    int64_t plantStatus, sampleResult, bankResult;
} CosimLoop;

EXPORT size_t fastrot_loop_size(void) { return sizeof(CosimLoop); }

/* Step k's sample: the plant to t_k (unless the caller advanced it), then the sensors. */
EXPORT int fastrot_loop_sample(CosimLoop *loop, int64_t k) {
    const double time = (double)k * loop->h;
    if (loop->advance != NULL) {
        const int status = loop->advance(loop->plant, time, loop->truth);
        if (status != 0) {
            loop->plantStatus = status;
            return STOP_PLANT;
        }
    }
    const int result = loop->sample(loop->sensors, loop->truth, time, loop->sampleValues);
    if (result >= 0) loop->sampledStep = k;
    if (result != 0) { /* an error, or noise blocks to refill */
        loop->sampleResult = result;
        return STOP_SENSORS;
    }
    return 0;
}

/* Step k's estimate and record: the flown estimator's estimate for t_k goes into its row k and it
 * consumes the sample of t_k; then row k of the recorder. */
EXPORT int fastrot_loop_record(CosimLoop *loop, int64_t k) {
    if (k < 0 || k >= loop->rows) return STOP_ROWS;
    loop->counts[0] = (int32_t)*loop->magCount;
    loop->counts[1] = (int32_t)*loop->gpsCount;
    const int failed = loop->bankStep(loop->bank, loop->count, loop->components, loop->times, loop->haveCounts,
                                      loop->lastCounts, loop->outputs, loop->records, (size_t)k,
                                      loop->sampleValues, loop->counts, loop->h, loop->statuses);
    if (failed != -1) {
        loop->bankResult = failed;
        return STOP_BANK;
    }
    loop->timeColumn[k] = (double)k * loop->h;
    loop->phaseColumn[k] = (int16_t)loop->phaseIndex;
    loop->magColumn[k] = *loop->magCount;
    loop->gpsColumn[k] = *loop->gpsCount;
    for (int64_t i = 0; i < loop->copyCount; ++i) {
        const size_t width = (size_t)loop->copyWidths[i];
        memcpy(loop->copyTables[i] + (size_t)k * width, loop->copySources[i], width * sizeof(double));
    }
    loop->recordedRows = k + 1;
    return 0;
}

/* From a sampled step `from` to the next tick `to`: record `from`, then sample every step up to
 * `to` and record each but `to` (whose controller tick comes first). Stops early as the two calls
 * above do; sampledStep and recordedRows say how far it got. */
EXPORT int fastrot_loop_fly(CosimLoop *loop, int64_t from, int64_t to) {
    int stop = fastrot_loop_record(loop, from);
    for (int64_t k = from + 1; k <= to && stop == 0; ++k) {
        stop = fastrot_loop_sample(loop, k);
        if (stop == 0 && k < to) stop = fastrot_loop_record(loop, k);
    }
    return stop;
}
