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
 */
#include <stddef.h>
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
