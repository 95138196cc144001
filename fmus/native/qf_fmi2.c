/* quadfleet's FMU library: the FMI 2.0 co-simulation interface over qf_core.
 *
 * Value references: Real 0 .. nR-1, then Integer, Boolean, String in turn (adapter.Layout order), so each
 * type's value reference range is one block of the slave's buffer of that type. fmi2Integer (int) and
 * fmi2Boolean (int) are converted from / to the slave's int64 and 1-byte boolean buffers.
 */
#include <limits.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "qf_core.h"

/* The FMI 2.0 logger takes a printf format: the message goes as the format with every '%' doubled, so a
 * host that formats shows it exactly and one that does not still shows the text. */
static void qf_log2(qf_instance *inst, int status, const char *category, const char *message) {
    fmi2CallbackFunctions *cb = inst->host_callbacks;
    if (!cb || !cb->logger) return;
    size_t n = 0;
    for (const char *p = message; *p; p++) n += *p == '%' ? 2 : 1;
    char *format = malloc(n + 1);
    if (!format) return;
    char *q = format;
    for (const char *p = message; *p; p++) {
        *q++ = *p;
        if (*p == '%') *q++ = '%';
    }
    *q = '\0';
    cb->logger(cb->componentEnvironment, inst->name, (fmi2Status)status, category, format);
    free(format);
}

#define INST ((qf_instance *)c)
#define NEED(cond, ...)                                                    \
    do {                                                                   \
        if (!(cond)) {                                                     \
            qf_logf(INST, QF_ERROR, "logStatusError", __VA_ARGS__);         \
            return fmi2Error;                                              \
        }                                                                  \
    } while (0)
#define NOT_NULL() \
    if (!c) return fmi2Error

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    NOT_NULL();
    (void)nCategories;
    (void)categories;
    INST->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)visible;
    fmi2CallbackFunctions *cb = malloc(sizeof *cb);
    if (!cb) return NULL;
    if (functions) {
        *cb = *functions;
    } else {
        memset(cb, 0, sizeof *cb);
    }
    if (fmuType != fmi2CoSimulation) {
        if (cb->logger) {
            cb->logger(cb->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                       "quadfleet FMU: only co-simulation is supported (fmuType = fmi2CoSimulation)");
        }
        free(cb);
        return NULL;
    }
    char *resources = qf_resource_path(fmuResourceLocation);
    if (!resources && cb->logger) {
        cb->logger(cb->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                   "quadfleet FMU: fmuResourceLocation %s is not a local file URI",
                   fmuResourceLocation ? fmuResourceLocation : "(null)");
    }
    if (!resources) {
        free(cb);
        return NULL;
    }
    /* qf_instantiate owns cb from here on, also when it fails */
    qf_instance *inst = qf_instantiate(2, instanceName, fmuGUID, resources, loggingOn ? 1 : 0, qf_log2, NULL, cb, NULL);
    free(resources);
    return inst;
}

void fmi2FreeInstance(fmi2Component c) { qf_free(INST); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    NOT_NULL();
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    NEED(INST->state == QF_INSTANTIATED, "quadfleet FMU %s: fmi2SetupExperiment is not allowed in %s", INST->name,
         qf_state_name(INST->state));
    INST->start_time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    NOT_NULL();
    NEED(INST->state == QF_INSTANTIATED, "quadfleet FMU %s: fmi2EnterInitializationMode is not allowed in %s",
         INST->name, qf_state_name(INST->state));
    return (fmi2Status)qf_enter_initialization(INST);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    NOT_NULL();
    NEED(INST->state == QF_INITIALIZATION, "quadfleet FMU %s: fmi2ExitInitializationMode is not allowed in %s",
         INST->name, qf_state_name(INST->state));
    return (fmi2Status)qf_exit_initialization(INST);
}

fmi2Status fmi2Terminate(fmi2Component c) {
    NOT_NULL();
    NEED(INST->state == QF_STEPPING || INST->state == QF_FAILED,
         "quadfleet FMU %s: fmi2Terminate is not allowed in %s", INST->name, qf_state_name(INST->state));
    return (fmi2Status)qf_terminate(INST);
}

fmi2Status fmi2Reset(fmi2Component c) {
    NOT_NULL();
    return (fmi2Status)qf_reset(INST);
}

/* --- values --------------------------------------------------------------------------------------------- */
static int qf_index2(qf_instance *inst, const char *fname, int type, fmi2ValueReference vr, size_t *index) {
    if (vr < inst->base[type] || vr - inst->base[type] >= inst->size[type]) {
        qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s: value reference %u is not a variable of this type",
                inst->name, fname, vr);
        return -1;
    }
    *index = vr - inst->base[type];
    return 0;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    NOT_NULL();
    const double *buf = INST->buffer[QF_REAL];
    size_t n = INST->size[QF_REAL];
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= n) {
            size_t index;
            qf_index2(INST, "fmi2GetReal", QF_REAL, vr[i], &index);
            return fmi2Error;
        }
        value[i] = buf[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    NOT_NULL();
    double *buf = INST->buffer[QF_REAL];
    size_t n = INST->size[QF_REAL];
    const uint8_t *role = INST->role[QF_REAL];
    for (size_t i = 0; i < nvr; i++) { /* all or nothing: check first */
        size_t index;
        if (vr[i] >= n) return qf_index2(INST, "fmi2SetReal", QF_REAL, vr[i], &index), fmi2Error;
        if (role[vr[i]] != QF_INPUT || INST->state == QF_TERMINATED) {
            if (qf_check_write(INST, "fmi2SetReal", QF_REAL, vr[i]) != QF_OK) return fmi2Error;
        }
    }
    for (size_t i = 0; i < nvr; i++) buf[vr[i]] = value[i];
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    NOT_NULL();
    const int64_t *buf = INST->buffer[QF_INTEGER];
    for (size_t i = 0; i < nvr; i++) {
        size_t index;
        if (qf_index2(INST, "fmi2GetInteger", QF_INTEGER, vr[i], &index) != 0) return fmi2Error;
        NEED(buf[index] >= INT_MIN && buf[index] <= INT_MAX,
             "quadfleet FMU %s: fmi2GetInteger: value reference %u holds %lld, beyond the range of fmi2Integer",
             INST->name, vr[i], (long long)buf[index]);
        value[i] = (fmi2Integer)buf[index];
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    NOT_NULL();
    int64_t *buf = INST->buffer[QF_INTEGER];
    for (size_t i = 0; i < nvr; i++) {
        size_t index;
        if (qf_index2(INST, "fmi2SetInteger", QF_INTEGER, vr[i], &index) != 0) return fmi2Error;
        if (qf_check_write(INST, "fmi2SetInteger", QF_INTEGER, index) != QF_OK) return fmi2Error;
    }
    for (size_t i = 0; i < nvr; i++) buf[vr[i] - INST->base[QF_INTEGER]] = value[i];
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    NOT_NULL();
    const uint8_t *buf = INST->buffer[QF_BOOLEAN];
    for (size_t i = 0; i < nvr; i++) {
        size_t index;
        if (qf_index2(INST, "fmi2GetBoolean", QF_BOOLEAN, vr[i], &index) != 0) return fmi2Error;
        value[i] = buf[index] ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    NOT_NULL();
    uint8_t *buf = INST->buffer[QF_BOOLEAN];
    for (size_t i = 0; i < nvr; i++) {
        size_t index;
        if (qf_index2(INST, "fmi2SetBoolean", QF_BOOLEAN, vr[i], &index) != 0) return fmi2Error;
        if (qf_check_write(INST, "fmi2SetBoolean", QF_BOOLEAN, index) != QF_OK) return fmi2Error;
    }
    for (size_t i = 0; i < nvr; i++) buf[vr[i] - INST->base[QF_BOOLEAN]] = value[i] ? 1 : 0;
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    NOT_NULL();
    for (size_t i = 0; i < nvr; i++) {
        size_t index;
        if (qf_index2(INST, "fmi2GetString", QF_STRING, vr[i], &index) != 0) return fmi2Error;
        if (qf_get_string(INST, index, &value[i]) != QF_OK) return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    NOT_NULL();
    for (size_t i = 0; i < nvr; i++) {
        size_t index;
        if (qf_index2(INST, "fmi2SetString", QF_STRING, vr[i], &index) != 0) return fmi2Error;
        if (qf_check_write(INST, "fmi2SetString", QF_STRING, index) != QF_OK) return fmi2Error;
    }
    for (size_t i = 0; i < nvr; i++) {
        int st = qf_set_string(INST, vr[i] - INST->base[QF_STRING], value[i]);
        if (st > QF_WARNING) return (fmi2Status)st;
    }
    return fmi2OK;
}

/* --- FMU states ------------------------------------------------------------------------------------------ */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    NOT_NULL();
    return (fmi2Status)qf_get_state(INST, (qf_state **)FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    NOT_NULL();
    NEED(FMUstate != NULL, "quadfleet FMU %s: fmi2SetFMUstate: no state given", INST->name);
    return (fmi2Status)qf_set_state(INST, (qf_state *)FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    NOT_NULL();
    return (fmi2Status)qf_free_state(INST, (qf_state **)FMUstate);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    NOT_NULL();
    (void)FMUstate;
    (void)size;
    NEED(0, "quadfleet FMU %s: FMU states cannot be serialized (canSerializeFMUstate = false)", INST->name);
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    NOT_NULL();
    (void)FMUstate;
    (void)serializedState;
    (void)size;
    NEED(0, "quadfleet FMU %s: FMU states cannot be serialized (canSerializeFMUstate = false)", INST->name);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    NOT_NULL();
    (void)serializedState;
    (void)size;
    (void)FMUstate;
    NEED(0, "quadfleet FMU %s: FMU states cannot be serialized (canSerializeFMUstate = false)", INST->name);
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    NOT_NULL();
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    NEED(0, "quadfleet FMU %s: no directional derivatives (providesDirectionalDerivative = false)", INST->name);
}

/* --- co-simulation --------------------------------------------------------------------------------------- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    NOT_NULL();
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    NEED(0, "quadfleet FMU %s: inputs are held over a step (canInterpolateInputs = false)", INST->name);
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    NOT_NULL();
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    NEED(0, "quadfleet FMU %s: no output derivatives (maxOutputDerivativeOrder = 0)", INST->name);
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    NOT_NULL();
    (void)noSetFMUStatePriorToCurrentPoint;
    return (fmi2Status)qf_do_step(INST, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    NOT_NULL();
    NEED(0, "quadfleet FMU %s: doStep is synchronous, there is nothing to cancel", INST->name);
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    NOT_NULL();
    (void)value;
    NEED(0, "quadfleet FMU %s: fmi2GetStatus(%d): doStep is synchronous, no pending status", INST->name, (int)s);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    NOT_NULL();
    NEED(s == fmi2LastSuccessfulTime, "quadfleet FMU %s: fmi2GetRealStatus(%d) is not provided", INST->name, (int)s);
    *value = INST->time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    NOT_NULL();
    (void)value;
    NEED(0, "quadfleet FMU %s: fmi2GetIntegerStatus(%d) is not provided", INST->name, (int)s);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    NOT_NULL();
    NEED(s == fmi2Terminated, "quadfleet FMU %s: fmi2GetBooleanStatus(%d) is not provided", INST->name, (int)s);
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    NOT_NULL();
    (void)value;
    NEED(0, "quadfleet FMU %s: fmi2GetStringStatus(%d) is not provided", INST->name, (int)s);
}
