/*
 * The importer's side, not part of the FMU: step several FMI 2.0 co-simulation instances of one
 * FMU binary on the same IMU sample with a single call from Python.
 *
 * fastrot's co-simulation feeds every sample to the estimator it flies on and to its shadows. From
 * Python each instance costs a handful of ctypes calls (SetReal, SetInteger when the magnetometer
 * counter moved, DoStep, GetReal, GetBoolean, GetInteger): about 4 us, most of a 200 Hz loop's
 * budget once six shadows fly along. This loop makes exactly the same FMI calls, in the same
 * order, through the function pointers of the binary that fmpy loaded; the FMU does not know the
 * difference. fastrot.estimator.EstimatorBank drives it and fastrot.fmu.build_bank() compiles it.
 *
 * A BankWorker does the same on a thread of its own, for instances whose estimates nothing in the
 * loop waits for (the shadows): it steps rows of the co-simulation's recorded sample table as they
 * are published, while the loop goes on with the plant and the estimator it flies on. Each instance
 * is only ever called from one thread at a time, and the FMU keeps no global state, so the
 * estimates are the ones the synchronous bank gives (fastrot.estimator.BackgroundBank).
 */
#define _POSIX_C_SOURCE 200809L /* pthreads under -std=c99 */

#include <pthread.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"

#define MAX_FLAGS 16 /* Boolean and Integer outputs per instance that fit the scratch arrays */
#define COUNTERS 2   /* the sample counters: magnetometer samples, GPS fixes */

typedef struct {
    fmi2SetRealTYPE *setReal;
    fmi2SetIntegerTYPE *setInteger;
    fmi2DoStepTYPE *doStep;
    fmi2GetRealTYPE *getReal;
    fmi2GetBooleanTYPE *getBoolean;
    fmi2GetIntegerTYPE *getInteger;
    const fmi2ValueReference *inputs; /* the sample's Real inputs, in the sample buffer's order */
    size_t inputCount;
    fmi2ValueReference counters[COUNTERS]; /* magCount, gpsCount (Integer inputs) */
    const fmi2ValueReference *reals;  /* outputs, read into outputs[i][0 ..] */
    size_t realCount;
    const fmi2ValueReference *booleans; /* then these, as 0.0 / 1.0 */
    size_t booleanCount;
    const fmi2ValueReference *integers; /* then these */
    size_t integerCount;
} Fmi2Bank;

/* Step instance i = 0 .. count-1 from times[i] by h on `sample` and the sample counters `counts`
 * (magCount, gpsCount): set the inputs, set the counters if none were set yet (haveCounts[i] 0) or
 * they differ from lastCounts[i][..], doStep, advance times[i], read the outputs
 * into outputs[i]. statuses[i] gets each doStep status. Returns -1, or the index of the first
 * instance whose doStep failed (status above fmi2Warning); the instances after it are not
 * stepped. Returns -2 without stepping when the flag counts exceed MAX_FLAGS.
 *
 * Before any instance steps, each outputs[i] (the estimate for the sample's instant) is copied to
 * row `recordRow` of records[i], a table of rows as wide as the outputs, where records[i] is not
 * NULL: the co-simulation's recorder, which would otherwise copy them from Python. */
__attribute__((visibility("default"))) int fastrot_bank_step(
    const Fmi2Bank *bank, size_t count, fmi2Component const components[], fmi2Real times[],
    int haveCounts[], fmi2Integer lastCounts[][COUNTERS], fmi2Real *const outputs[],
    fmi2Real *const records[], size_t recordRow, const fmi2Real sample[],
    const fmi2Integer counts[COUNTERS], fmi2Real h, fmi2Status statuses[])
{
    if (bank->booleanCount > MAX_FLAGS || bank->integerCount > MAX_FLAGS) {
        return -2;
    }
    const size_t width = bank->realCount + bank->booleanCount + bank->integerCount;
    for (size_t i = 0; i < count; ++i) {
        if (records[i] != NULL) {
            memcpy(records[i] + recordRow * width, outputs[i], width * sizeof(fmi2Real));
        }
    }
    fmi2Boolean flags[MAX_FLAGS];
    fmi2Integer integerOutputs[MAX_FLAGS];
    for (size_t i = 0; i < count; ++i) {
        fmi2Component component = components[i];
        bank->setReal(component, bank->inputs, bank->inputCount, sample);
        if (!haveCounts[i] || counts[0] != lastCounts[i][0] || counts[1] != lastCounts[i][1]) {
            bank->setInteger(component, bank->counters, COUNTERS, counts);
            lastCounts[i][0] = counts[0];
            lastCounts[i][1] = counts[1];
            haveCounts[i] = 1;
        }
        statuses[i] = bank->doStep(component, times[i], h, fmi2True);
        if (statuses[i] > fmi2Warning) {
            return (int)i;
        }
        times[i] += h;
        fmi2Real *out = outputs[i];
        bank->getReal(component, bank->reals, bank->realCount, out);
        bank->getBoolean(component, bank->booleans, bank->booleanCount, flags);
        bank->getInteger(component, bank->integers, bank->integerCount, integerOutputs);
        for (size_t j = 0; j < bank->booleanCount; ++j) {
            out[bank->realCount + j] = flags[j] ? 1.0 : 0.0;
        }
        for (size_t j = 0; j < bank->integerCount; ++j) {
            out[bank->realCount + bank->booleanCount + j] = (fmi2Real)integerOutputs[j];
        }
    }
    return -1;
}

/* The rows of a recorded sample table: row r is samples[r * sampleWidth ..], its counters
 * magCounts[r] and gpsCounts[r]. The worker steps row r with fastrot_bank_step(..., recordRow = r,
 * ...) once the loop has published rows beyond r. */
typedef struct {
    const Fmi2Bank *bank;
    size_t count;
    fmi2Component const *components;
    fmi2Real *times;
    int *haveCounts;
    fmi2Integer (*lastCounts)[COUNTERS];
    fmi2Real *const *outputs;
    fmi2Real *const *records;
    fmi2Status *statuses;
    const fmi2Real *samples;
    size_t sampleWidth;
    const int64_t *magCounts;
    const int64_t *gpsCounts;
    fmi2Real h;

    pthread_t thread;
    pthread_mutex_t lock;      /* guards the fields below */
    pthread_cond_t published;  /* more rows, or stop */
    pthread_cond_t stepped;    /* rows done, or a failure */
    size_t publishedRows;      /* rows the loop has recorded and handed over */
    int idle;                  /* 1 while the worker waits for rows: only then is it woken */
    size_t steppedRows;        /* rows every instance has stepped */
    int stopping;
    int failed;                /* -1, or the instance whose step failed at row failedRow */
    size_t failedRow;
} BankWorker;

static void *worker_main(void *argument)
{
    BankWorker *worker = argument;
    pthread_mutex_lock(&worker->lock);
    for (;;) {
        while (worker->steppedRows == worker->publishedRows && !worker->stopping) {
            worker->idle = 1;
            pthread_cond_wait(&worker->published, &worker->lock);
            worker->idle = 0;
        }
        if (worker->steppedRows == worker->publishedRows) {
            break; /* stopping, and every published row is stepped */
        }
        const size_t until = worker->publishedRows;
        size_t row = worker->steppedRows;
        pthread_mutex_unlock(&worker->lock); /* the rows below `until` are the worker's alone */
        int failed = -1;
        for (; row < until; ++row) {
            const fmi2Integer counts[COUNTERS] = {(fmi2Integer)worker->magCounts[row],
                                                  (fmi2Integer)worker->gpsCounts[row]};
            failed = fastrot_bank_step(worker->bank, worker->count, worker->components, worker->times,
                                       worker->haveCounts, worker->lastCounts, worker->outputs,
                                       worker->records, row, worker->samples + row * worker->sampleWidth,
                                       counts, worker->h, worker->statuses);
            if (failed >= 0) {
                break;
            }
        }
        pthread_mutex_lock(&worker->lock);
        worker->steppedRows = row;
        pthread_cond_broadcast(&worker->stepped);
        if (failed >= 0) {
            worker->failed = failed;
            worker->failedRow = row;
            break;
        }
    }
    worker->stopping = 1;
    pthread_cond_broadcast(&worker->stepped);
    pthread_mutex_unlock(&worker->lock);
    return NULL;
}

/* Start a worker on the arrays of fastrot_bank_step and the sample table; they must outlive it.
 * NULL if the flag counts exceed MAX_FLAGS or no thread could be made. */
__attribute__((visibility("default"))) BankWorker *fastrot_worker_start(
    const Fmi2Bank *bank, size_t count, fmi2Component const components[], fmi2Real times[],
    int haveCounts[], fmi2Integer lastCounts[][COUNTERS], fmi2Real *const outputs[],
    fmi2Real *const records[], fmi2Status statuses[], const fmi2Real *samples, size_t sampleWidth,
    const int64_t *magCounts, const int64_t *gpsCounts, fmi2Real h)
{
    if (bank->booleanCount > MAX_FLAGS || bank->integerCount > MAX_FLAGS) {
        return NULL;
    }
    BankWorker *worker = malloc(sizeof *worker);
    if (worker == NULL) {
        return NULL;
    }
    *worker = (BankWorker){.bank = bank, .count = count, .components = components, .times = times,
                           .haveCounts = haveCounts, .lastCounts = lastCounts, .outputs = outputs,
                           .records = records, .statuses = statuses, .samples = samples,
                           .sampleWidth = sampleWidth, .magCounts = magCounts, .gpsCounts = gpsCounts,
                           .h = h, .failed = -1};
    pthread_mutex_init(&worker->lock, NULL);
    pthread_cond_init(&worker->published, NULL);
    pthread_cond_init(&worker->stepped, NULL);
    if (pthread_create(&worker->thread, NULL, worker_main, worker) != 0) {
        pthread_cond_destroy(&worker->stepped);
        pthread_cond_destroy(&worker->published);
        pthread_mutex_destroy(&worker->lock);
        free(worker);
        return NULL;
    }
    return worker;
}

/* Hand rows below `rows` to the worker (recorded, never to change again); fewer than before is a
 * no-op. Returns -1, or the instance whose step failed (the worker has stopped). */
__attribute__((visibility("default"))) int fastrot_worker_publish(BankWorker *worker, size_t rows)
{
    pthread_mutex_lock(&worker->lock);
    if (rows > worker->publishedRows && !worker->stopping) {
        worker->publishedRows = rows;
        if (worker->idle) {
            pthread_cond_signal(&worker->published);
        }
    }
    const int failed = worker->failed;
    pthread_mutex_unlock(&worker->lock);
    return failed;
}

/* Publish rows below `rows` and wait until they are stepped, or the worker has stopped (after a
 * failure, or fastrot_worker_stop). Returns -1, or the failed instance (its row in *failedRow);
 * *steppedRows gets the rows stepped so far. */
__attribute__((visibility("default"))) int fastrot_worker_wait(BankWorker *worker, size_t rows,
                                                               size_t *steppedRows, size_t *failedRow)
{
    (void)fastrot_worker_publish(worker, rows);
    pthread_mutex_lock(&worker->lock);
    while (worker->steppedRows < rows && !worker->stopping) {
        pthread_cond_wait(&worker->stepped, &worker->lock);
    }
    *steppedRows = worker->steppedRows;
    *failedRow = worker->failedRow;
    const int failed = worker->failed;
    pthread_mutex_unlock(&worker->lock);
    return failed;
}

/* Step every published row, end the thread and free the worker; the same result as the last
 * fastrot_worker_wait. */
__attribute__((visibility("default"))) int fastrot_worker_stop(BankWorker *worker, size_t *steppedRows,
                                                               size_t *failedRow)
{
    pthread_mutex_lock(&worker->lock);
    worker->stopping = 1;
    pthread_cond_signal(&worker->published);
    pthread_mutex_unlock(&worker->lock);
    pthread_join(worker->thread, NULL);
    *steppedRows = worker->steppedRows;
    *failedRow = worker->failedRow;
    const int failed = worker->failed;
    pthread_cond_destroy(&worker->stepped);
    pthread_cond_destroy(&worker->published);
    pthread_mutex_destroy(&worker->lock);
    free(worker);
    return failed;
}
