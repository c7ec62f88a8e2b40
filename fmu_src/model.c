/*
 * The FMI-version-independent half of the DcmEstimator FMU (see model.h).
 *
 * Every refusal (illegal call sequence, unknown value reference, NULL argument, parameter out of
 * range) returns MODEL_ERROR with a log message naming what was wrong and leaves the instance
 * unchanged and usable, so an importer can recover from a bad call instead of losing the run.
 */
#include "model.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmu_variables.h"

static const char *const PHASE_NAMES[] = {"instantiated", "initialization mode", "step mode", "terminated",
                                          "failed (its estimate went non-finite; reset it)"};

void model_log(const ModelInstance *instance, ModelStatus status, const char *format, ...)
{
    char message[512];
    va_list arguments;
    if (instance == NULL || instance->logger == NULL) {
        return;
    }
    va_start(arguments, format);
    vsnprintf(message, sizeof message, format, arguments);
    va_end(arguments);
    instance->logger(instance->loggerEnvironment, instance->instanceName, status,
                     status == MODEL_WARNING ? "logStatusWarning" : "logStatusError", message);
}

ModelStatus model_refuse(const ModelInstance *instance, const char *function, const char *reason)
{
    model_log(instance, MODEL_ERROR, "%s: %s", function, reason);
    return MODEL_ERROR;
}

/* Checks the call is allowed in the current phase; `allowed` is a bit set of ModelPhase. */
static int phase_allows(const ModelInstance *instance, const char *function, unsigned int allowed)
{
    if (allowed & (1u << instance->data.phase)) {
        return 1;
    }
    model_log(instance, MODEL_ERROR, "%s: not allowed while the instance is %s", function,
              PHASE_NAMES[instance->data.phase]);
    return 0;
}

#define IN(phase) (1u << (phase))

static unsigned char *member_address(ModelInstance *instance, const FmuVariable *variable);
static void store_member(unsigned char *address, FmuStorage storage, double value);

void model_reset(ModelInstance *instance)
{
    size_t vr;
    memset(&instance->data, 0, sizeof instance->data);
    instance->data.phase = PHASE_INSTANTIATED;
    dcm_reset(&instance->data.state);
    /* Start values come from the variable table, so they are exactly the model description's. */
    for (vr = 0; vr < FMU_VARIABLE_COUNT; vr++) {
        const FmuVariable *variable = &FMU_VARIABLES[vr];
        if (variable->causality == FMU_INPUT || variable->causality == FMU_PARAMETER) {
            store_member(member_address(instance, variable), variable->storage, variable->start);
        }
    }
}

ModelInstance *model_instantiate(const char *instanceName, const char *instantiationToken,
                                 ModelLogger logger, const void *environment, size_t environmentSize)
{
    ModelInstance *instance;
    void *loggerEnvironment = (void *)environment; /* only for the refusals below */
    if (instanceName == NULL) {
        if (logger != NULL) {
            logger(loggerEnvironment, "", MODEL_ERROR, "logStatusError", "instantiate: instanceName is NULL");
        }
        return NULL;
    }
    if (instantiationToken == NULL || strcmp(instantiationToken, FMU_INSTANTIATION_TOKEN) != 0) {
        if (logger != NULL) {
            char message[256];
            snprintf(message, sizeof message,
                     "instantiate: instantiation token %s does not match this binary's %s",
                     instantiationToken != NULL ? instantiationToken : "(NULL)", FMU_INSTANTIATION_TOKEN);
            logger(loggerEnvironment, instanceName, MODEL_ERROR, "logStatusError", message);
        }
        return NULL;
    }
    instance = calloc(1, sizeof *instance);
    if (instance == NULL) {
        return NULL;
    }
    instance->instanceName = malloc(strlen(instanceName) + 1);
    instance->loggerEnvironment = malloc(environmentSize > 0 ? environmentSize : 1);
    if (instance->instanceName == NULL || instance->loggerEnvironment == NULL) {
        model_free(instance);
        return NULL;
    }
    strcpy(instance->instanceName, instanceName);
    if (environmentSize > 0) {
        memcpy(instance->loggerEnvironment, environment, environmentSize);
    }
    instance->logger = logger;
    model_reset(instance);
    return instance;
}

void model_free(ModelInstance *instance)
{
    if (instance != NULL) {
        free(instance->instanceName);
        free(instance->loggerEnvironment);
        free(instance);
    }
}

ModelStatus model_enter_initialization(ModelInstance *instance, const char *function, double startTime)
{
    if (!phase_allows(instance, function, IN(PHASE_INSTANTIATED))) {
        return MODEL_ERROR;
    }
    if (!isfinite(startTime)) {
        return model_refuse(instance, function, "the start time is not finite");
    }
    instance->data.time = startTime;
    instance->data.phase = PHASE_INITIALIZATION;
    return MODEL_OK;
}

ModelStatus model_exit_initialization(ModelInstance *instance, const char *function)
{
    if (!phase_allows(instance, function, IN(PHASE_INITIALIZATION))) {
        return MODEL_ERROR;
    }
    instance->data.phase = PHASE_STEP;
    return MODEL_OK;
}

ModelStatus model_terminate(ModelInstance *instance, const char *function)
{
    if (!phase_allows(instance, function, IN(PHASE_INITIALIZATION) | IN(PHASE_STEP) | IN(PHASE_FAILED))) {
        return MODEL_ERROR;
    }
    instance->data.phase = PHASE_TERMINATED;
    return MODEL_OK;
}

/* The estimate an importer reads: the attitude and the gains every other output derives from. */
static int estimate_finite(const DcmOutputs *out)
{
    int i, j;
    for (i = 0; i < 4; i++) {
        if (!isfinite(out->q[i])) return 0;
    }
    for (i = 0; i < 3; i++) {
        if (!isfinite(out->gyroGain[i]) || !isfinite(out->gyroDrift[i]) || !isfinite(out->feedback[i])) return 0;
        for (j = 0; j < 3; j++) {
            if (!isfinite(out->dcm[i][j])) return 0;
        }
    }
    return 1;
}

/* A step whose estimate is not finite never hands it out: the instance fails until it is reset. */
static ModelStatus refuse_non_finite(ModelInstance *instance, const char *function, ModelStatus status)
{
    if (estimate_finite(&instance->data.state.out)) {
        return status;
    }
    instance->data.phase = PHASE_FAILED;
    model_log(instance, MODEL_ERROR, "%s: the estimate went non-finite at t = %.6f s; the instance refuses "
              "further steps and reads until it is reset", function, instance->data.time);
    return MODEL_ERROR;
}

ModelStatus model_do_step(ModelInstance *instance, const char *function, double step)
{
    DcmStatus status;
    if (!phase_allows(instance, function, IN(PHASE_STEP))) {
        return MODEL_ERROR;
    }
    if (!(isfinite(step) && step > 0.0)) {
        model_log(instance, MODEL_ERROR, "%s: communication step size %g must be positive and finite",
                  function, step);
        return MODEL_ERROR;
    }
    status = dcm_step(&instance->data.state, &instance->data.params, &instance->data.inputs, step);
    switch (status) {
    case DCM_OK:
        instance->data.time += step;
        return refuse_non_finite(instance, function, MODEL_OK);
    case DCM_WARNING_REJECTED:
        instance->data.time += step;
        model_log(instance, MODEL_WARNING,
                  "%s: sample at t = %.6f s rejected: %s; the estimate holds (%ld rejected so far)",
                  function, instance->data.time, dcm_invalid_input(&instance->data.inputs),
                  (long)instance->data.state.out.rejectedSamples);
        return refuse_non_finite(instance, function, MODEL_WARNING);
    case DCM_ERROR_BAD_STEP:
        model_log(instance, MODEL_ERROR, "%s: step size %g is beyond the estimator's limit", function, step);
        return MODEL_ERROR;
    default: {
        const char *invalid = dcm_invalid_parameter(&instance->data.params);
        model_log(instance, MODEL_ERROR, "%s: the estimator refused to run (invalid: %s)", function,
                  invalid != NULL ? invalid : "arguments");
        return MODEL_ERROR;
    }
    }
}

/* ---- value access through the generated table ---- */

static unsigned char *member_address(ModelInstance *instance, const FmuVariable *variable)
{
    unsigned char *base = variable->causality == FMU_INDEPENDENT ? (unsigned char *)&instance->data
                        : variable->causality == FMU_INPUT ? (unsigned char *)&instance->data.inputs
                        : variable->causality == FMU_PARAMETER ? (unsigned char *)&instance->data.params
                        : (unsigned char *)&instance->data.state.out;
    return base + variable->offset;
}

static double load_member(const unsigned char *address, FmuStorage storage)
{
    switch (storage) {
    case FMU_STORE_DOUBLE: { double v; memcpy(&v, address, sizeof v); return v; }
    case FMU_STORE_INT: { int v; memcpy(&v, address, sizeof v); return (double)v; }
    default: { int32_t v; memcpy(&v, address, sizeof v); return (double)v; }
    }
}

static void store_member(unsigned char *address, FmuStorage storage, double value)
{
    switch (storage) {
    case FMU_STORE_DOUBLE: memcpy(address, &value, sizeof value); break;
    case FMU_STORE_INT: { int v = (int)value; memcpy(address, &v, sizeof v); break; }
    default: { int32_t v = (int32_t)value; memcpy(address, &v, sizeof v); break; }
    }
}

/* The caller's element i as a double (exact for int32 and Booleans). */
static double load_value(const void *values, size_t i, FmuType type, size_t booleanWidth)
{
    switch (type) {
    case FMU_REAL: return ((const double *)values)[i];
    case FMU_INTEGER: return (double)((const int32_t *)values)[i];
    default:
        if (booleanWidth == sizeof(int)) {
            return ((const int *)values)[i] != 0;
        }
        return ((const unsigned char *)values)[i] != 0;
    }
}

static void store_value(void *values, size_t i, FmuType type, size_t booleanWidth, double value)
{
    switch (type) {
    case FMU_REAL: ((double *)values)[i] = value; break;
    case FMU_INTEGER: ((int32_t *)values)[i] = (int32_t)value; break;
    default:
        if (booleanWidth == sizeof(int)) {
            ((int *)values)[i] = value != 0.0;
        } else {
            ((unsigned char *)values)[i] = value != 0.0;
        }
    }
}

static const char *const TYPE_NAMES[] = {"Real", "Integer", "Boolean"};

/* The table row for vr if it exists and has the expected type; logs why not otherwise. */
static const FmuVariable *lookup(const ModelInstance *instance, const char *function, unsigned int vr,
                                 FmuType type)
{
    if (vr >= FMU_VARIABLE_COUNT) {
        model_log(instance, MODEL_ERROR, "%s: unknown value reference %u", function, vr);
        return NULL;
    }
    if (FMU_VARIABLES[vr].type != type) {
        model_log(instance, MODEL_ERROR, "%s: value reference %u (%s) is %s, not %s", function, vr,
                  FMU_VARIABLES[vr].name, TYPE_NAMES[FMU_VARIABLES[vr].type], TYPE_NAMES[type]);
        return NULL;
    }
    return &FMU_VARIABLES[vr];
}

static int arguments_present(const ModelInstance *instance, const char *function, size_t n,
                             const unsigned int vr[], const void *values)
{
    if (n > 0 && (vr == NULL || values == NULL)) {
        model_log(instance, MODEL_ERROR, "%s: NULL value-reference or value array for %lu values",
                  function, (unsigned long)n);
        return 0;
    }
    return 1;
}

static ModelStatus set_values(ModelInstance *instance, const char *function, FmuType type,
                              const unsigned int vr[], size_t n, const void *values, size_t booleanWidth)
{
    size_t i;
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (!arguments_present(instance, function, n, vr, values)
        || !phase_allows(instance, function, IN(PHASE_INSTANTIATED) | IN(PHASE_INITIALIZATION) | IN(PHASE_STEP))) {
        return MODEL_ERROR;
    }
    for (i = 0; i < n; i++) {
        const FmuVariable *variable = lookup(instance, function, vr[i], type);
        double value;
        if (variable == NULL) {
            return MODEL_ERROR;
        }
        if (variable->causality == FMU_OUTPUT || variable->causality == FMU_INDEPENDENT) {
            model_log(instance, MODEL_ERROR, "%s: %s is %s and cannot be set", function, variable->name,
                      variable->causality == FMU_OUTPUT ? "an output" : "the independent variable");
            return MODEL_ERROR;
        }
        value = load_value(values, i, type, booleanWidth);
        if (variable->hasRange && !(isfinite(value) && value >= variable->min && value <= variable->max)) {
            model_log(instance, MODEL_ERROR,
                      "%s: parameter %s = %g refused: it must be finite and within [%g, %g]; it keeps %g",
                      function, variable->name, value, variable->min, variable->max,
                      load_member(member_address(instance, variable), variable->storage));
            return MODEL_ERROR;
        }
        if (variable->causality == FMU_PARAMETER) {
            /* The core has its own consistency rules: refuse what it would not run with. */
            const double previous = load_member(member_address(instance, variable), variable->storage);
            const char *invalid;
            store_member(member_address(instance, variable), variable->storage, value);
            invalid = dcm_invalid_parameter(&instance->data.params);
            if (invalid != NULL) {
                store_member(member_address(instance, variable), variable->storage, previous);
                model_log(instance, MODEL_ERROR, "%s: parameter %s = %g refused by the estimator (%s invalid); "
                          "it keeps %g", function, variable->name, value, invalid, previous);
                return MODEL_ERROR;
            }
        } else {
            store_member(member_address(instance, variable), variable->storage, value);
        }
    }
    return MODEL_OK;
}

static ModelStatus get_values(ModelInstance *instance, const char *function, FmuType type,
                              const unsigned int vr[], size_t n, void *values, size_t booleanWidth)
{
    size_t i;
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (!arguments_present(instance, function, n, vr, values)
        || !phase_allows(instance, function, IN(PHASE_INITIALIZATION) | IN(PHASE_STEP) | IN(PHASE_TERMINATED))) {
        return MODEL_ERROR;
    }
    for (i = 0; i < n; i++) {
        const FmuVariable *variable = lookup(instance, function, vr[i], type);
        if (variable == NULL) {
            return MODEL_ERROR;
        }
        store_value(values, i, type, booleanWidth,
                    load_member(member_address(instance, variable), variable->storage));
    }
    return MODEL_OK;
}

ModelStatus model_set_real(ModelInstance *instance, const char *function, const unsigned int vr[],
                           size_t n, const double values[])
{
    return set_values(instance, function, FMU_REAL, vr, n, values, 0);
}

ModelStatus model_get_real(ModelInstance *instance, const char *function, const unsigned int vr[],
                           size_t n, double values[])
{
    return get_values(instance, function, FMU_REAL, vr, n, values, 0);
}

ModelStatus model_set_integer(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, const int32_t values[])
{
    return set_values(instance, function, FMU_INTEGER, vr, n, values, 0);
}

ModelStatus model_get_integer(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, int32_t values[])
{
    return get_values(instance, function, FMU_INTEGER, vr, n, values, 0);
}

ModelStatus model_set_boolean(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, const void *values, size_t booleanWidth)
{
    return set_values(instance, function, FMU_BOOLEAN, vr, n, values, booleanWidth);
}

ModelStatus model_get_boolean(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, void *values, size_t booleanWidth)
{
    return get_values(instance, function, FMU_BOOLEAN, vr, n, values, booleanWidth);
}

/* ---- FMU states ---- */

/* The serialized form starts with this header so that bytes from another binary (another
 * interface or another struct layout) are refused instead of being copied into the state. */
typedef struct {
    char magic[8];
    uint64_t dataSize;
    char token[40];
} SerializedHeader;

static const char SERIALIZED_MAGIC[8] = {'D', 'C', 'M', 'S', 'T', 'A', 'T', 'E'};

ModelStatus model_get_state(ModelInstance *instance, const char *function, void **state)
{
    ModelData *snapshot;
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (state == NULL) {
        return model_refuse(instance, function, "the FMU-state pointer is NULL");
    }
    /* An importer may hand back a snapshot to be overwritten in place (FMI 2 and 3 allow it). */
    snapshot = *state != NULL ? (ModelData *)*state : malloc(sizeof *snapshot);
    if (snapshot == NULL) {
        return model_refuse(instance, function, "out of memory");
    }
    memcpy(snapshot, &instance->data, sizeof *snapshot);
    *state = snapshot;
    return MODEL_OK;
}

ModelStatus model_set_state(ModelInstance *instance, const char *function, const void *state)
{
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (state == NULL) {
        return model_refuse(instance, function, "the FMU state is NULL");
    }
    memcpy(&instance->data, state, sizeof instance->data);
    return MODEL_OK;
}

ModelStatus model_free_state(ModelInstance *instance, const char *function, void **state)
{
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (state == NULL) {
        return model_refuse(instance, function, "the FMU-state pointer is NULL");
    }
    free(*state);
    *state = NULL;
    return MODEL_OK;
}

static size_t serialized_size(void)
{
    return sizeof(SerializedHeader) + sizeof(ModelData);
}

ModelStatus model_serialized_size(ModelInstance *instance, const char *function, size_t *size)
{
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (size == NULL) {
        return model_refuse(instance, function, "size is NULL");
    }
    *size = serialized_size();
    return MODEL_OK;
}

static void fill_header(SerializedHeader *header)
{
    memset(header, 0, sizeof *header);
    memcpy(header->magic, SERIALIZED_MAGIC, sizeof SERIALIZED_MAGIC);
    header->dataSize = sizeof(ModelData);
    strncpy(header->token, FMU_INSTANTIATION_TOKEN, sizeof header->token - 1);
}

ModelStatus model_serialize(ModelInstance *instance, const char *function, const void *state,
                            unsigned char *buffer, size_t size)
{
    SerializedHeader header;
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (state == NULL || buffer == NULL) {
        return model_refuse(instance, function, "NULL FMU state or buffer");
    }
    if (size < serialized_size()) {
        model_log(instance, MODEL_ERROR, "%s: buffer of %lu bytes, %lu needed", function,
                  (unsigned long)size, (unsigned long)serialized_size());
        return MODEL_ERROR;
    }
    fill_header(&header);
    memcpy(buffer, &header, sizeof header);
    memcpy(buffer + sizeof header, state, sizeof(ModelData));
    return MODEL_OK;
}

ModelStatus model_deserialize(ModelInstance *instance, const char *function,
                              const unsigned char *buffer, size_t size, void **state)
{
    SerializedHeader expected;
    ModelData *snapshot;
    if (instance == NULL) {
        return MODEL_ERROR;
    }
    if (buffer == NULL || state == NULL) {
        return model_refuse(instance, function, "NULL buffer or FMU-state pointer");
    }
    fill_header(&expected);
    if (size != serialized_size() || memcmp(buffer, &expected, sizeof expected) != 0) {
        return model_refuse(instance, function,
                            "the bytes are not a state serialized by this DcmEstimator binary");
    }
    snapshot = malloc(sizeof *snapshot);
    if (snapshot == NULL) {
        return model_refuse(instance, function, "out of memory");
    }
    memcpy(snapshot, buffer + sizeof expected, sizeof *snapshot);
    if ((unsigned int)snapshot->phase > PHASE_TERMINATED) {
        free(snapshot);
        return model_refuse(instance, function, "the serialized state is corrupt");
    }
    *state = snapshot;
    return MODEL_OK;
}
