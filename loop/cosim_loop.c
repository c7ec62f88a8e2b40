/*
 * The co-simulation's steps and controller ticks, in C (fastrot.cosim.simulate drives them and
 * states the order of operations).
 *
 * Nothing in a step or a tick needs Python: the plant integrates to the sample instant, the sensors
 * sample it, the phase clock checks whether the phase is over, the controller sets the surface
 * commands, the estimator the controller flies on steps, and the step is recorded. Each part is the
 * one the Python objects use, called here through the function pointers and state they hand over
 * (fastrot.cosim._Steps fills this struct):
 *   the plant      loop/jsbsim_plant.c's fastrot_jsbsim_advance and fastrot_jsbsim_set_controls
 *                  (NULL: a plant that Python advances, the turntable, or whose controls Python
 *                  sets: the loop then returns to Python for each);
 *   the sensors    sensors/sensor_model.c's fastrot_sensor_sample;
 *   the controller controller/stabilization.c's fastrot_controller_update;
 *   the bank       fmu_src/fmi2_bank.c's fastrot_bank_step (the flown estimator's FMI calls);
 *   the recorder's tables (fastrot.cosim.Recorder), which the bank's record tables belong to.
 * fastrot_loop_run goes on until a number of rows is recorded or something needs Python: a phase
 * change, the end of the phases, the plant stopping, a noise block to refill, an error. It can be
 * called again from where it stopped: the steps sampled, ticked and recorded are kept here.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define EXPORT __attribute__((visibility("default")))

typedef int (*AdvanceFunction)(void *plant, double time, double *truth);
typedef void (*SetControlsFunction)(void *plant, const double commands[3]);
typedef int (*SampleFunction)(void *sensors, const double *truth, double time, double *out);
typedef int (*ControllerUpdateFunction)(void *controller, double time, int64_t mode, const double dcm[9],
                                        const double rate[3], double airspeed, const double stick[3],
                                        double commands[3]);
typedef int (*BankStepFunction)(const void *bank, size_t count, void *const components[], double times[],
                                int haveCounts[], int32_t lastCounts[][2], double *const outputs[],
                                double *const records[], size_t recordRow, const double sample[],
                                const int32_t counts[2], double h, int statuses[]);

#define MAX_COPIES 4      /* recorder channels copied per step: truth, controls, sensors */

/* Why fastrot_loop_run stopped (0: the rows asked for are recorded). */
#define STOP_PLANT 1      /* the plant stopped (plantStatus): the step was not sampled             */
#define STOP_SENSORS 2    /* sampleResult < 0: an error, the step was not sampled; > 0: sampled,
                             and a noise block is to be refilled before the next sample           */
#define STOP_BANK 3       /* the flown estimator refused the step (bankResult): not recorded      */
#define STOP_ROWS 4       /* the step is beyond the recorder's rows: nothing done                 */
#define STOP_ADVANCE 5    /* Python is to advance the plant to the step, then set advancedStep    */
#define STOP_CONTROLS 6   /* Python is to set the plant's controls to `controls`                  */
#define STOP_PHASE 7      /* the phase clock moved on to phaseIndex at the tick of clockStep      */
#define STOP_END 8        /* the last phase is over at the tick of clockStep: nothing more to do  */
#define STOP_CONTROLLER 9 /* the controller refused the tick (its time went backwards)            */
#define STOP_COMMANDS 10  /* the controller's commands are not finite: not handed to the plant   */

/* fastrot.scenario.CONDITION_SIGNALS, in order (fastrot.cosim._LOOP_SIGNALS) */
enum { AIRSPEED_MPS, ALTITUDE_M, HEIGHT_AGL_M, BODY_RATE_DPS, ROLL_DEG, PITCH_DEG, RECOVERED, NO_SIGNAL = -1 };
/* where fastrot.plant.TRUTH_LAYOUT keeps them */
enum { TRUTH_DCM = 0, TRUTH_BODY_RATE = 9, TRUTH_ALTITUDE = 26, TRUTH_HEIGHT_AGL = 27, TRUTH_AIRSPEED = 28 };

static const double DEGREES_PER_RADIAN = 180.0 / 3.14159265358979323846; /* as Python's math.degrees */

/* A scenario phase (fastrot.scenario.Phase; fastrot.cosim._LoopPhase mirrors it). */
typedef struct {
    double duration;             /* s */
    double stick[3];
    double untilAbove, untilBelow; /* NaN: no such condition */
    int64_t mode;                /* fastrot.controller.MODES' index */
    int64_t untilSignal;         /* NO_SIGNAL, or the signal the phase may end on */
} LoopPhase;

/* fastrot.cosim._CosimLoop mirrors this struct (fastrot_loop_size checks the two agree). */
typedef struct {
    AdvanceFunction advance;
    SetControlsFunction setControls;
    void *plant;
    double *truth;
    SampleFunction sample;
    void *sensors;
    double *sampleValues;
    const int64_t *magCount, *gpsCount; /* the sensor model's delivery counters */
    ControllerUpdateFunction controllerUpdate;
    void *controller;
    const int64_t *recovered;           /* the controller's flag: the current recovery is done */
    const double *controllerDcm, *controllerRate, *controllerAirspeed; /* the estimate's, or the truth's */
    double *controls;                   /* the surface commands, recorded with each step */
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
    const LoopPhase *phases;
    int64_t phaseCount;
    int64_t controllerEvery; /* IMU steps per controller tick: ticks at the steps k with k % this == 0 */
    int64_t phaseIndex;      /* the phase flown, recorded with each step */
    double phaseStart;       /* when it started, s */
    int64_t advancedStep;    /* the last step Python advanced the plant to (advance NULL) */
    int64_t sampledStep;     /* the last step sampled */
    int64_t clockStep;       /* the last tick the phase clock ran at */
    int64_t tickedStep;      /* the last tick the controller ran at */
    int64_t recordedRows;    /* steps recorded: rows 0 .. recordedRows - 1 */
    int64_t plantStatus, sampleResult, bankResult;
} CosimLoop;

EXPORT size_t fastrot_loop_size(void) { return sizeof(CosimLoop); }

/* Step k's sample: the plant to t_k (unless Python advances it), then the sensors. */
static int sample_step(CosimLoop *loop, int64_t k) {
    const double time = (double)k * loop->h;
    if (loop->advance != NULL) {
        const int status = loop->advance(loop->plant, time, loop->truth);
        if (status != 0) {
            loop->plantStatus = status;
            return STOP_PLANT;
        }
    } else if (loop->advancedStep < k) {
        return STOP_ADVANCE;
    }
    const int result = loop->sample(loop->sensors, loop->truth, time, loop->sampleValues);
    if (result >= 0) loop->sampledStep = k;
    if (result != 0) { /* an error, or noise blocks to refill */
        loop->sampleResult = result;
        return STOP_SENSORS;
    }
    return 0;
}

/* The value of a phase's condition signal at the sample just taken. */
static double signal_value(const CosimLoop *loop, int64_t signal) {
    const double *truth = loop->truth;
    switch (signal) {
    case AIRSPEED_MPS: return truth[TRUTH_AIRSPEED];
    case ALTITUDE_M: return truth[TRUTH_ALTITUDE];
    case HEIGHT_AGL_M: return truth[TRUTH_HEIGHT_AGL];
    case BODY_RATE_DPS: {
        const double *rate = truth + TRUTH_BODY_RATE;
        return sqrt(rate[0] * rate[0] + rate[1] * rate[1] + rate[2] * rate[2]) * DEGREES_PER_RADIAN;
    }
    case ROLL_DEG: return atan2(truth[TRUTH_DCM + 7], truth[TRUTH_DCM + 8]) * DEGREES_PER_RADIAN;
    case PITCH_DEG: {
        const double sine = truth[TRUTH_DCM + 6];
        return -asin(sine < -1.0 ? -1.0 : sine > 1.0 ? 1.0 : sine) * DEGREES_PER_RADIAN;
    }
    default: return *loop->recovered ? 1.0 : 0.0; /* RECOVERED */
    }
}

/* The phase clock at the tick of step k: the phase is over on its time limit or its condition, and
 * the next one starts (one phase per tick at most). */
static int run_clock(CosimLoop *loop, int64_t k) {
    const double time = (double)k * loop->h;
    const LoopPhase *phase = &loop->phases[loop->phaseIndex];
    int over = time >= loop->phaseStart + phase->duration - 1e-9;
    if (!over && phase->untilSignal != NO_SIGNAL) {
        const double value = signal_value(loop, phase->untilSignal);
        over = value > phase->untilAbove || value < phase->untilBelow; /* false for NaN: no condition */
    }
    if (!over) return 0;
    if (loop->phaseIndex + 1 == loop->phaseCount) return STOP_END;
    ++loop->phaseIndex;
    loop->phaseStart = time;
    return STOP_PHASE;
}

/* The controller at the tick of step k, on the estimate (or the truth) for t_k. */
static int run_controller(CosimLoop *loop, int64_t k) {
    const LoopPhase *phase = &loop->phases[loop->phaseIndex];
    if (loop->controllerUpdate(loop->controller, (double)k * loop->h, phase->mode, loop->controllerDcm,
                               loop->controllerRate, *loop->controllerAirspeed, phase->stick, loop->controls) != 0) {
        return STOP_CONTROLLER;
    }
    for (int i = 0; i < 3; ++i) {
        if (!isfinite(loop->controls[i])) return STOP_COMMANDS;
    }
    if (loop->setControls == NULL) return STOP_CONTROLS;
    loop->setControls(loop->plant, loop->controls);
    return 0;
}

/* Step k's estimate and record: the flown estimator's estimate for t_k goes into its row k and it
 * consumes the sample of t_k; then row k of the recorder. */
static int record_step(CosimLoop *loop, int64_t k) {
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

/* Step after step, each sampled, ticked (on controller ticks: the phase clock, then the
 * controller) and recorded, until `untilRows` rows are recorded or something stops it (the STOP_
 * codes above). Called again, it goes on from where it stopped. */
EXPORT int fastrot_loop_run(CosimLoop *loop, int64_t untilRows) {
    for (;;) {
        const int64_t k = loop->recordedRows;
        if (k >= untilRows) return 0;
        int stop = 0;
        if (loop->sampledStep < k) stop = sample_step(loop, k);
        if (stop == 0 && k % loop->controllerEvery == 0) {
            if (loop->clockStep < k) {
                loop->clockStep = k;
                stop = run_clock(loop, k);
            }
            if (stop == 0 && loop->tickedStep < k) {
                loop->tickedStep = k;
                stop = run_controller(loop, k);
            }
        }
        if (stop == 0) stop = record_step(loop, k);
        if (stop != 0) return stop;
    }
}
