/* quadfleet's FMU library: the FMI 3.0 co-simulation interface over qf_core.
 *
 * Value reference 0 is the independent variable time; every other one is one (array) variable of the
 * slave's table: a type, an offset into that type's buffer and an element count. Float64, Int64 and
 * Boolean are the slave's buffer types; the other numeric types, binaries and clocks have no variables.
 * Every function of the FMI 3.0 API is exported; those of interfaces this FMU does not implement (Model
 * Exchange, Scheduled Execution, Event Mode, Configuration Mode) log why and return fmi3Error.
 */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "qf_core.h"

static void qf_log3(qf_instance *inst, int status, const char *category, const char *message) {
    fmi3LogMessageCallback log = (fmi3LogMessageCallback)inst->host_log;
    if (log) log(inst->host_env, (fmi3Status)status, category, message);
}

#define INST ((qf_instance *)instance)
#define NEED(cond, ...)                                                    \
    do {                                                                   \
        if (!(cond)) {                                                     \
            qf_logf(INST, QF_ERROR, "logStatusError", __VA_ARGS__);         \
            return fmi3Error;                                              \
        }                                                                  \
    } while (0)
#define NOT_NULL() \
    if (!instance) return fmi3Error
#define UNSUPPORTED(what)                                                                             \
    do {                                                                                              \
        NOT_NULL();                                                                                   \
        qf_logf(INST, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s", INST->name, what);          \
        return fmi3Error;                                                                             \
    } while (0)

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    NOT_NULL();
    (void)nCategories;
    (void)categories;
    INST->logging_on = loggingOn ? 1 : 0;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError", "quadfleet FMU: co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)visible;
    (void)eventModeUsed; /* hasEventMode = false: the FMU never asks for Event Mode */
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    char *resources = qf_resource_path(resourcePath);
    if (!resources) {
        if (logMessage) {
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "quadfleet FMU: no resourcePath (the FMU's resources folder holds its Python code)");
        }
        return NULL;
    }
    qf_instance *inst = qf_instantiate(3, instanceName, instantiationToken, resources, loggingOn ? 1 : 0, qf_log3,
                                       instanceEnvironment, NULL, (void *)logMessage);
    free(resources);
    return inst;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError", "quadfleet FMU: co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { qf_free(INST); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    NOT_NULL();
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    NEED(INST->state == QF_INSTANTIATED, "quadfleet FMU %s: fmi3EnterInitializationMode is not allowed in %s",
         INST->name, qf_state_name(INST->state));
    INST->start_time = startTime;
    return (fmi3Status)qf_enter_initialization(INST);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    NOT_NULL();
    NEED(INST->state == QF_INITIALIZATION, "quadfleet FMU %s: fmi3ExitInitializationMode is not allowed in %s",
         INST->name, qf_state_name(INST->state));
    return (fmi3Status)qf_exit_initialization(INST); /* no Event Mode: straight into Step Mode */
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) { UNSUPPORTED("no Event Mode (hasEventMode = false)"); }

fmi3Status fmi3Terminate(fmi3Instance instance) {
    NOT_NULL();
    NEED(INST->state == QF_STEPPING || INST->state == QF_FAILED,
         "quadfleet FMU %s: fmi3Terminate is not allowed in %s", INST->name, qf_state_name(INST->state));
    return (fmi3Status)qf_terminate(INST);
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    NOT_NULL();
    return (fmi3Status)qf_reset(INST);
}

/* --- values --------------------------------------------------------------------------------------------- */
static const char *type_names[] = {"Float64", "Int64", "Boolean", "String"};

/* Check the value references (type, and for Set writability) and that they hold nValues values. */
static int qf_check3(qf_instance *inst, const char *fname, int type, const fmi3ValueReference vrs[], size_t nvr,
                     size_t n_values, int write) {
    size_t total = 0;
    for (size_t i = 0; i < nvr; i++) {
        fmi3ValueReference vr = vrs[i];
        if (vr >= inst->n_vars || inst->vars[vr].type != type) {
            qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s: value reference %u is not a %s variable",
                    inst->name, fname, vr, type_names[type]);
            return -1;
        }
        const qf_var *v = &inst->vars[vr];
        if (write) {
            if (v->role == QF_INDEPENDENT) {
                qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s: time cannot be set", inst->name, fname);
                return -1;
            }
            if (v->count && (v->role != QF_INPUT || inst->state == QF_TERMINATED) &&
                qf_check_write(inst, fname, type, v->offset) != QF_OK) {
                return -1;
            }
        }
        total += v->count;
    }
    if (total != n_values) {
        qf_logf(inst, QF_ERROR, "logStatusError",
                "quadfleet FMU %s: %s: the value references hold %zu values, nValues is %zu", inst->name, fname, total,
                n_values);
        return -1;
    }
    return 0;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, fmi3Float64 values[],
                          size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3GetFloat64", QF_REAL, vrs, nvr, nValues, 0) != 0) return fmi3Error;
    const double *buf = INST->buffer[QF_REAL];
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        if (v->role == QF_INDEPENDENT) {
            *values++ = INST->time;
        } else {
            memcpy(values, buf + v->offset, v->count * sizeof(double));
            values += v->count;
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3SetFloat64", QF_REAL, vrs, nvr, nValues, 1) != 0) return fmi3Error;
    double *buf = INST->buffer[QF_REAL];
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        memcpy(buf + v->offset, values, v->count * sizeof(double));
        values += v->count;
    }
    return fmi3OK;
}

fmi3Status fmi3GetInt64(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, fmi3Int64 values[],
                        size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3GetInt64", QF_INTEGER, vrs, nvr, nValues, 0) != 0) return fmi3Error;
    const int64_t *buf = INST->buffer[QF_INTEGER];
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        memcpy(values, buf + v->offset, v->count * sizeof(int64_t));
        values += v->count;
    }
    return fmi3OK;
}

fmi3Status fmi3SetInt64(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, const fmi3Int64 values[],
                        size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3SetInt64", QF_INTEGER, vrs, nvr, nValues, 1) != 0) return fmi3Error;
    int64_t *buf = INST->buffer[QF_INTEGER];
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        memcpy(buf + v->offset, values, v->count * sizeof(int64_t));
        values += v->count;
    }
    return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, fmi3Boolean values[],
                          size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3GetBoolean", QF_BOOLEAN, vrs, nvr, nValues, 0) != 0) return fmi3Error;
    const uint8_t *buf = INST->buffer[QF_BOOLEAN];
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        for (size_t k = 0; k < v->count; k++) *values++ = buf[v->offset + k] ? fmi3True : fmi3False;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                          const fmi3Boolean values[], size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3SetBoolean", QF_BOOLEAN, vrs, nvr, nValues, 1) != 0) return fmi3Error;
    uint8_t *buf = INST->buffer[QF_BOOLEAN];
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        for (size_t k = 0; k < v->count; k++) buf[v->offset + k] = *values++ ? 1 : 0;
    }
    return fmi3OK;
}

fmi3Status fmi3GetString(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, fmi3String values[],
                         size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3GetString", QF_STRING, vrs, nvr, nValues, 0) != 0) return fmi3Error;
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        for (size_t k = 0; k < v->count; k++) {
            if (qf_get_string(INST, v->offset + k, values++) != QF_OK) return fmi3Error;
        }
    }
    return fmi3OK;
}

fmi3Status fmi3SetString(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, const fmi3String values[],
                         size_t nValues) {
    NOT_NULL();
    if (qf_check3(INST, "fmi3SetString", QF_STRING, vrs, nvr, nValues, 1) != 0) return fmi3Error;
    for (size_t i = 0; i < nvr; i++) {
        const qf_var *v = &INST->vars[vrs[i]];
        for (size_t k = 0; k < v->count; k++) {
            int st = qf_set_string(INST, v->offset + k, *values++);
            if (st > QF_WARNING) return (fmi3Status)st;
        }
    }
    return fmi3OK;
}

/* The numeric types without variables: only empty calls succeed. */
#define NO_VARIABLES(fname, ctype, cnst)                                                                      \
    fmi3Status fname(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, cnst ctype values[],  \
                     size_t nValues) {                                                                        \
        NOT_NULL();                                                                                           \
        (void)vrs;                                                                                            \
        (void)values;                                                                                         \
        NEED(nvr == 0 && nValues == 0, "quadfleet FMU %s: %s: this FMU has no variables of this type",        \
             INST->name, #fname);                                                                             \
        return fmi3OK;                                                                                        \
    }
NO_VARIABLES(fmi3GetFloat32, fmi3Float32, )
NO_VARIABLES(fmi3GetInt8, fmi3Int8, )
NO_VARIABLES(fmi3GetUInt8, fmi3UInt8, )
NO_VARIABLES(fmi3GetInt16, fmi3Int16, )
NO_VARIABLES(fmi3GetUInt16, fmi3UInt16, )
NO_VARIABLES(fmi3GetInt32, fmi3Int32, )
NO_VARIABLES(fmi3GetUInt32, fmi3UInt32, )
NO_VARIABLES(fmi3GetUInt64, fmi3UInt64, )
NO_VARIABLES(fmi3SetFloat32, fmi3Float32, const)
NO_VARIABLES(fmi3SetInt8, fmi3Int8, const)
NO_VARIABLES(fmi3SetUInt8, fmi3UInt8, const)
NO_VARIABLES(fmi3SetInt16, fmi3Int16, const)
NO_VARIABLES(fmi3SetUInt16, fmi3UInt16, const)
NO_VARIABLES(fmi3SetInt32, fmi3Int32, const)
NO_VARIABLES(fmi3SetUInt32, fmi3UInt32, const)
NO_VARIABLES(fmi3SetUInt64, fmi3UInt64, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, size_t valueSizes[],
                         fmi3Binary values[], size_t nValues) {
    NOT_NULL();
    (void)vrs;
    (void)valueSizes;
    (void)values;
    NEED(nvr == 0 && nValues == 0, "quadfleet FMU %s: fmi3GetBinary: this FMU has no Binary variables", INST->name);
    return fmi3OK;
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    NOT_NULL();
    (void)vrs;
    (void)valueSizes;
    (void)values;
    NEED(nvr == 0 && nValues == 0, "quadfleet FMU %s: fmi3SetBinary: this FMU has no Binary variables", INST->name);
    return fmi3OK;
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, fmi3Clock values[]) {
    (void)vrs;
    (void)nvr;
    (void)values;
    UNSUPPORTED("fmi3GetClock: no clocks");
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr, const fmi3Clock values[]) {
    (void)vrs;
    (void)nvr;
    (void)values;
    UNSUPPORTED("fmi3SetClock: no clocks");
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference;
    (void)nDependencies;
    UNSUPPORTED("the dependencies are in the model description (providesPerElementDependencies = false)");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    UNSUPPORTED("the dependencies are in the model description (providesPerElementDependencies = false)");
}

/* --- FMU states ------------------------------------------------------------------------------------------ */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    NOT_NULL();
    return (fmi3Status)qf_get_state(INST, (qf_state **)FMUState);
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    NOT_NULL();
    NEED(FMUState != NULL, "quadfleet FMU %s: fmi3SetFMUState: no state given", INST->name);
    return (fmi3Status)qf_set_state(INST, (qf_state *)FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    NOT_NULL();
    return (fmi3Status)qf_free_state(INST, (qf_state **)FMUState);
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    (void)FMUState;
    (void)size;
    UNSUPPORTED("FMU states cannot be serialized (canSerializeFMUState = false)");
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    (void)FMUState;
    (void)serializedState;
    (void)size;
    UNSUPPORTED("FMU states cannot be serialized (canSerializeFMUState = false)");
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    (void)serializedState;
    (void)size;
    (void)FMUState;
    UNSUPPORTED("FMU states cannot be serialized (canSerializeFMUState = false)");
}

/* --- derivatives ------------------------------------------------------------------------------------------ */
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    UNSUPPORTED("no directional derivatives (providesDirectionalDerivatives = false)");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    UNSUPPORTED("no adjoint derivatives (providesAdjointDerivatives = false)");
}

/* --- configuration, clocks, events ----------------------------------------------------------------------- */
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    UNSUPPORTED("no structural parameters: the fleet size is fixed at export (export-fmus --agents N)");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { UNSUPPORTED("no Configuration Mode"); }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                  fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)vrs;
    (void)nvr;
    (void)intervals;
    (void)qualifiers;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                   fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)vrs;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                               fmi3Float64 shifts[]) {
    (void)vrs;
    (void)nvr;
    (void)shifts;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)vrs;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                  const fmi3Float64 intervals[]) {
    (void)vrs;
    (void)nvr;
    (void)intervals;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vrs;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                               const fmi3Float64 shifts[]) {
    (void)vrs;
    (void)nvr;
    (void)shifts;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)vrs;
    (void)nvr;
    (void)counters;
    (void)resolutions;
    UNSUPPORTED("no clocks");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) { UNSUPPORTED("no Event Mode"); }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate;
    (void)terminateSimulation;
    (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged;
    (void)nextEventTimeDefined;
    (void)nextEventTime;
    UNSUPPORTED("no Event Mode (hasEventMode = false)");
}

/* --- Model Exchange: not provided --------------------------------------------------------------------- */
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { UNSUPPORTED("co-simulation only"); }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)enterEventMode;
    (void)terminateSimulation;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates;
    (void)nContinuousStates;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    (void)derivatives;
    (void)nContinuousStates;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators;
    (void)nEventIndicators;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates;
    (void)nContinuousStates;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    (void)nominals;
    (void)nContinuousStates;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    (void)nEventIndicators;
    UNSUPPORTED("co-simulation only");
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    (void)nContinuousStates;
    UNSUPPORTED("co-simulation only");
}

/* --- co-simulation --------------------------------------------------------------------------------------- */
fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    NOT_NULL();
    /* without Event Mode the FMU is in Step Mode right after initialisation; tolerated there as a no-op */
    NEED(INST->state == QF_STEPPING, "quadfleet FMU %s: fmi3EnterStepMode is not allowed in %s", INST->name,
         qf_state_name(INST->state));
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vrs[], size_t nvr,
                                    const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues) {
    (void)vrs;
    (void)nvr;
    (void)orders;
    (void)values;
    (void)nValues;
    UNSUPPORTED("no output derivatives (maxOutputDerivativeOrder = 0)");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn,
                      fmi3Float64 *lastSuccessfulTime) {
    NOT_NULL();
    (void)noSetFMUStatePriorToCurrentPoint;
    int st = qf_do_step(INST, currentCommunicationPoint, communicationStepSize);
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = INST->time;
    return (fmi3Status)st;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference;
    (void)activationTime;
    UNSUPPORTED("no Scheduled Execution");
}
