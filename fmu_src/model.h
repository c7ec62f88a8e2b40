/*
 * The FMI-version-independent half of the DcmEstimator FMU: one instance of the estimator core
 * with its parameters and inputs, the call-sequence rules, value access through the generated
 * variable table, and FMU-state snapshots. fmi2_glue.c and fmi3_glue.c translate the FMI 2.0 and
 * FMI 3.0 calls onto these functions, so both versions behave identically.
 */
#ifndef FASTROT_FMU_MODEL_H
#define FASTROT_FMU_MODEL_H

#include <stddef.h>
#include <stdint.h>
#include "dcm_estimator.h"

/* Numerically equal to fmi2Status and fmi3Status. */
typedef enum {
    MODEL_OK = 0,
    MODEL_WARNING = 1,
    MODEL_DISCARD = 2,
    MODEL_ERROR = 3,
    MODEL_FATAL = 4
} ModelStatus;

typedef enum {
    PHASE_INSTANTIATED,
    PHASE_INITIALIZATION,
    PHASE_STEP,
    PHASE_TERMINATED,
    PHASE_FAILED      /* the estimate went non-finite: only reset, terminate or free from here */
} ModelPhase;

/* The glue's bridge to the importer's logger; `message` is already formatted. */
typedef void (*ModelLogger)(void *environment, const char *instanceName, ModelStatus status,
                            const char *category, const char *message);

/* Everything an FMU state snapshot captures. */
typedef struct {
    ModelPhase phase;
    double time;
    DcmParams params;
    DcmInputs inputs;
    DcmState state;
} ModelData;

typedef struct {
    char *instanceName;       /* our copy: the importer's string may be temporary */
    ModelLogger logger;       /* may be NULL (FMI 3 allows a NULL logMessage) */
    void *loggerEnvironment;  /* our copy of the glue's logger context, passed to `logger` */
    ModelData data;
} ModelInstance;

/* The glue's logger context (`environmentSize` bytes, e.g. the importer's callback and its
 * environment) is copied, since the importer's structs need not outlive the call. Returns NULL
 * (after logging why, if it can) when the token is not this binary's or memory runs out. */
ModelInstance *model_instantiate(const char *instanceName, const char *instantiationToken,
                                 ModelLogger logger, const void *environment, size_t environmentSize);
void model_free(ModelInstance *instance);
/* Back to the just-instantiated state: default parameters and inputs, fresh estimator. */
void model_reset(ModelInstance *instance);

void model_log(const ModelInstance *instance, ModelStatus status, const char *format, ...);

/* Logs "<function>: <what is wrong>" and returns MODEL_ERROR; for refusals in the glue. */
ModelStatus model_refuse(const ModelInstance *instance, const char *function, const char *reason);

ModelStatus model_enter_initialization(ModelInstance *instance, const char *function, double startTime);
ModelStatus model_exit_initialization(ModelInstance *instance, const char *function);
ModelStatus model_terminate(ModelInstance *instance, const char *function);
ModelStatus model_do_step(ModelInstance *instance, const char *function, double step);

/* Value access. `values` holds n elements: double for Real, int32_t for Integer; Booleans are
 * `booleanWidth` bytes wide (sizeof(fmi2Boolean) or sizeof(fmi3Boolean)), nonzero = true. */
ModelStatus model_set_real(ModelInstance *instance, const char *function, const unsigned int vr[],
                           size_t n, const double values[]);
ModelStatus model_get_real(ModelInstance *instance, const char *function, const unsigned int vr[],
                           size_t n, double values[]);
ModelStatus model_set_integer(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, const int32_t values[]);
ModelStatus model_get_integer(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, int32_t values[]);
ModelStatus model_set_boolean(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, const void *values, size_t booleanWidth);
ModelStatus model_get_boolean(ModelInstance *instance, const char *function, const unsigned int vr[],
                              size_t n, void *values, size_t booleanWidth);

/* FMU states: heap snapshots of ModelData; serialized as a small header plus the snapshot. */
ModelStatus model_get_state(ModelInstance *instance, const char *function, void **state);
ModelStatus model_set_state(ModelInstance *instance, const char *function, const void *state);
ModelStatus model_free_state(ModelInstance *instance, const char *function, void **state);
/* The size of a serialized FMU state, into *size (refused when size is NULL). */
ModelStatus model_serialized_size(ModelInstance *instance, const char *function, size_t *size);
ModelStatus model_serialize(ModelInstance *instance, const char *function, const void *state,
                            unsigned char *buffer, size_t size);
ModelStatus model_deserialize(ModelInstance *instance, const char *function,
                              const unsigned char *buffer, size_t size, void **state);

#endif
