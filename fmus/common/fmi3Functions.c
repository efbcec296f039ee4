/* FMI 3.0 entry points over the FMI-neutral model interface (model.h), in the style of the
 * Modelica Reference FMUs and of fmi2Functions.c: every entry point checks the call against the
 * mask of the states in which it is allowed and logs an illegal call sequence instead of
 * crashing.  An FMU state is a copy of the instance's SimState; its serialisation is a header
 * plus those bytes.  The same model.c serves this file and fmi2Functions.c.
 *
 * Interfaces: model exchange and co-simulation (without event mode: hasEventMode="false", so
 * eventModeUsed is refused).  Scheduled execution, clocks, configuration mode, directional and
 * adjoint derivatives, variable dependencies and output derivatives are not provided: their
 * entry points exist (importers such as FMPy load every FMI 3 function) and return fmi3Error
 * with a log message.  Variables are Float64, Int32 and (with HAS_BOOLEAN_VARIABLES in the
 * model's config.h) Boolean; the other types' getters and
 * setters accept an empty list and refuse any value reference.
 *
 * Source-code FMUs prefix the function names with MODEL_IDENTIFIER_; define DISABLE_PREFIX (as
 * buildDescription.xml does) to build a binary FMU with the standard names.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

#if !defined(DISABLE_PREFIX) && !defined(FMI3_FUNCTION_PREFIX)
#define pasteA(a, b) a##b
#define pasteB(a, b) pasteA(a, b)
#define FMI3_FUNCTION_PREFIX pasteB(MODEL_IDENTIFIER, _)
#endif
#include "fmi3Functions.h"

/* FMI 3 Step Mode is the co-simulation state FMI 2 calls StepComplete */
#define StepMode StepComplete

#define ALL_STATES (StartAndEnd | Instantiated | InitializationMode | EventMode | \
                    ContinuousTimeMode | StepComplete | StepInProgress | StepFailed | \
                    StepCanceled | Terminated | ErrorState | FatalState)
#define MASK_fmi3SetDebugLogging (ALL_STATES & ~(StartAndEnd | FatalState))
#define MASK_fmi3FreeInstance (ALL_STATES & ~(StartAndEnd | FatalState))
#define MASK_fmi3EnterInitializationMode Instantiated
#define MASK_fmi3ExitInitializationMode InitializationMode
#define MASK_fmi3EnterEventMode (EventMode | ContinuousTimeMode)
#define MASK_fmi3Terminate (EventMode | ContinuousTimeMode | StepMode | StepFailed)
#define MASK_fmi3Reset MASK_fmi3FreeInstance
#define MASK_fmi3GetValue (InitializationMode | EventMode | ContinuousTimeMode | StepMode | \
                           StepFailed | Terminated | ErrorState)
#define MASK_fmi3SetValue (Instantiated | InitializationMode | EventMode | ContinuousTimeMode | \
                           StepMode)
#define MASK_fmi3FMUState MASK_fmi3FreeInstance
#define MASK_fmi3Unsupported (ALL_STATES & ~(StartAndEnd | FatalState))
#define MASK_fmi3EvaluateDiscreteStates EventMode
#define MASK_fmi3UpdateDiscreteStates EventMode
#define MASK_fmi3EnterContinuousTimeMode EventMode
#define MASK_fmi3CompletedIntegratorStep ContinuousTimeMode
#define MASK_fmi3SetTime (EventMode | ContinuousTimeMode)
#define MASK_fmi3SetContinuousStates ContinuousTimeMode
#define MASK_fmi3GetDerivatives (InitializationMode | EventMode | ContinuousTimeMode | \
                                 Terminated | ErrorState)
#define MASK_fmi3GetNumbers ALL_STATES
#define MASK_fmi3EnterStepMode EventMode
#define MASK_fmi3DoStep StepMode

#define SERIAL_MAGIC 0x337a7453u /* "Stz3" */

typedef struct {
    uint32_t magic;
    uint32_t size;
} SerialHeader;

typedef struct {
    ModelInstance instance;
    fmi3InstanceEnvironment environment;
    fmi3LogMessageCallback logMessage;
} Fmi3Instance;

/* ---- logging ---- */

static void fmi3Log(void *environment, const char *instanceName, Status status,
                    const char *category, const char *message) {
    (void)instanceName;
    Fmi3Instance *w = (Fmi3Instance *)environment;
    if (w && w->logMessage) w->logMessage(w->environment, (fmi3Status)status, category, message);
}

static void logV(ModelInstance *comp, Status status, const char *category, const char *format,
                 va_list args) {
    char message[512];
    vsnprintf(message, sizeof message, format, args);
    if (comp->log) comp->log(comp->environment, comp->instanceName, status, category, message);
}

void logError(ModelInstance *comp, const char *format, ...) {
    if (!(comp->logCategories & LOG_STATUS_ERROR)) return;
    va_list args;
    va_start(args, format);
    logV(comp, Error, "logStatusError", format, args);
    va_end(args);
}

void logEvent(ModelInstance *comp, const char *format, ...) {
    if (!comp->loggingOn || !(comp->logCategories & LOG_EVENTS)) return;
    va_list args;
    va_start(args, format);
    logV(comp, OK, "logEvents", format, args);
    va_end(args);
}

static bool allowed(ModelInstance *comp, const char *function, int mask) {
    if (!comp) return false;
    if (comp->s.state & mask) return true;
    logError(comp, "%s: illegal call sequence (not allowed in state 0x%x)", function,
             (unsigned)comp->s.state);
    return false;
}

#define CHECK(function, mask)                                                 \
    ModelInstance *comp = (ModelInstance *)instance;                          \
    if (!comp) return fmi3Error;                                              \
    if (!allowed(comp, function, mask)) return fmi3Error

#define UNSUPPORTED(function, why)                                            \
    CHECK(function, MASK_fmi3Unsupported);                                    \
    logError(comp, "%s: %s", function, why);                                  \
    return fmi3Error

/* ---- inquire version, logging, instances ---- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    CHECK("fmi3SetDebugLogging", MASK_fmi3SetDebugLogging);
    return setDebugLogging(comp, "fmi3SetDebugLogging", loggingOn, nCategories, categories) == OK
               ? fmi3OK : fmi3Error;
}

static fmi3Instance instantiate(const char *function, InterfaceType type,
                                fmi3String instanceName, fmi3String instantiationToken,
                                fmi3Boolean loggingOn, fmi3InstanceEnvironment environment,
                                fmi3LogMessageCallback logMessage) {
    if (!instanceName || !instantiationToken ||
        strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        if (logMessage) {
            char message[256];
            snprintf(message, sizeof message, "%s: wrong instantiation token %s, expected %s",
                     function, instantiationToken ? instantiationToken : "(null)",
                     INSTANTIATION_TOKEN);
            logMessage(environment, fmi3Error, "logStatusError", message);
        }
        return NULL;
    }
    Fmi3Instance *w = (Fmi3Instance *)calloc(1, sizeof(Fmi3Instance));
    if (!w) return NULL;
    char *name = (char *)malloc(strlen(instanceName) + 1);
    if (!name) {
        free(w);
        return NULL;
    }
    strcpy(name, instanceName);
    w->environment = environment;
    w->logMessage = logMessage;
    ModelInstance *comp = &w->instance;
    comp->instanceName = name;
    comp->type = type;
    comp->environment = w;
    comp->log = fmi3Log;
    comp->loggingOn = loggingOn;
    comp->logCategories = LOG_ALL;
    comp->stopTime = INFINITY;
    setStartValues(comp);
    comp->s.time = 0.0;
    comp->s.state = Instantiated;
    return comp;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath;
    (void)visible;
#ifdef CO_SIMULATION_ONLY
    (void)instantiationToken;
    (void)loggingOn;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateModelExchange: this FMU implements co-simulation only");
    (void)instanceName;
    return NULL;
#else
    return instantiate("fmi3InstantiateModelExchange", ModelExchange, instanceName,
                       instantiationToken, loggingOn, instanceEnvironment, logMessage);
#endif
}

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed; /* steps never return early */
    (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    if (eventModeUsed) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: eventModeUsed refused "
                       "(hasEventMode=\"false\"; use model exchange for events)");
        return NULL;
    }
    return instantiate("fmi3InstantiateCoSimulation", CoSimulation, instanceName,
                       instantiationToken, loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: scheduled execution is not provided");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    ModelInstance *comp = (ModelInstance *)instance;
    if (!comp || !allowed(comp, "fmi3FreeInstance", MASK_fmi3FreeInstance)) return;
    free((void *)comp->instanceName);
    free(comp->environment); /* the Fmi3Instance that holds comp */
}

/* ---- initialization, events, termination ---- */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    CHECK("fmi3EnterInitializationMode", MASK_fmi3EnterInitializationMode);
    if (!isfinite(startTime)) {
        logError(comp, "fmi3EnterInitializationMode: start time %g is not finite", startTime);
        return fmi3Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        logError(comp, "fmi3EnterInitializationMode: stop time %g before the start time %g",
                 stopTime, startTime);
        return fmi3Error;
    }
    comp->s.time = startTime;
    comp->stopTime = stopTimeDefined ? stopTime : INFINITY;
    comp->s.state = InitializationMode;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    CHECK("fmi3ExitInitializationMode", MASK_fmi3ExitInitializationMode);
    if (validateParameters(comp) != OK) return fmi3Error; /* stays in initialization mode */
    if (initializeModel(comp) != OK) return fmi3Error;    /* the same (it logged why) */
    comp->s.state = comp->type == ModelExchange ? EventMode : StepMode;
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    CHECK("fmi3EnterEventMode", MASK_fmi3EnterEventMode);
    if (comp->type != ModelExchange) {
        logError(comp, "fmi3EnterEventMode: co-simulation without event mode");
        return fmi3Error;
    }
    comp->s.state = EventMode;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    CHECK("fmi3Terminate", MASK_fmi3Terminate);
    comp->s.state = Terminated;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    CHECK("fmi3Reset", MASK_fmi3Reset);
    memset(&comp->s, 0, sizeof comp->s);
    setStartValues(comp);
    comp->stopTime = INFINITY; /* until the next fmi3EnterInitializationMode */
    comp->s.state = Instantiated;
    return fmi3OK;
}

/* ---- getters and setters ---- */

static bool settable(ModelInstance *comp, const char *function, fmi3ValueReference vr) {
    if (isInput(vr) || (comp->s.state & (Instantiated | InitializationMode))) return true;
    logError(comp, "%s: value reference %u is not an input: it can be set only before "
             "fmi3ExitInitializationMode, and only if it is a parameter or has a start value",
             function, (unsigned)vr);
    return false;
}

static bool scalarArguments(ModelInstance *comp, const char *function, const void *vr,
                            size_t nvr, const void *values, size_t nValues) {
    if (nvr > 0 && (!vr || !values)) {
        logError(comp, "%s: null value reference or value array", function);
        return false;
    }
    if (nValues != nvr) {
        logError(comp, "%s: %zu values for %zu value references; expected one value each "
                 "(all variables are scalars)", function, nValues, nvr);
        return false;
    }
    return true;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    CHECK("fmi3GetFloat64", MASK_fmi3GetValue);
    if (!scalarArguments(comp, "fmi3GetFloat64", valueReferences, nValueReferences, values,
                         nValues))
        return fmi3Error;
    ModelInstance *view = initialView(comp), *from = view ? view : comp;
    fmi3Status status = fmi3OK;
    for (size_t i = 0; i < nValueReferences && status == fmi3OK; i++)
        if (getFloat64(from, valueReferences[i], &values[i]) != OK) status = fmi3Error;
    free(view);
    return status;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    CHECK("fmi3SetFloat64", MASK_fmi3SetValue);
    if (!scalarArguments(comp, "fmi3SetFloat64", valueReferences, nValueReferences, values,
                         nValues))
        return fmi3Error;
    SimState *saved = stateBeforeSet(comp, nValueReferences);
    fmi3Status status = fmi3OK;
    for (size_t i = 0; i < nValueReferences && status == fmi3OK; i++)
        if (!settable(comp, "fmi3SetFloat64", valueReferences[i]) ||
            setFloat64(comp, valueReferences[i], values[i]) != OK)
            status = fmi3Error;
    endSet(comp, saved, status != fmi3OK);
    return status;
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Int32 values[], size_t nValues) {
    CHECK("fmi3GetInt32", MASK_fmi3GetValue);
    if (!scalarArguments(comp, "fmi3GetInt32", valueReferences, nValueReferences, values,
                         nValues))
        return fmi3Error;
    ModelInstance *view = initialView(comp), *from = view ? view : comp;
    fmi3Status status = fmi3OK;
    for (size_t i = 0; i < nValueReferences && status == fmi3OK; i++)
        if (getInt32(from, valueReferences[i], &values[i]) != OK) status = fmi3Error;
    free(view);
    return status;
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Int32 values[], size_t nValues) {
    CHECK("fmi3SetInt32", MASK_fmi3SetValue);
    if (!scalarArguments(comp, "fmi3SetInt32", valueReferences, nValueReferences, values,
                         nValues))
        return fmi3Error;
    SimState *saved = stateBeforeSet(comp, nValueReferences);
    fmi3Status status = fmi3OK;
    for (size_t i = 0; i < nValueReferences && status == fmi3OK; i++)
        if (!settable(comp, "fmi3SetInt32", valueReferences[i]) ||
            setInt32(comp, valueReferences[i], values[i]) != OK)
            status = fmi3Error;
    endSet(comp, saved, status != fmi3OK);
    return status;
}

#ifdef HAS_BOOLEAN_VARIABLES
fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    CHECK("fmi3GetBoolean", MASK_fmi3GetValue);
    if (!scalarArguments(comp, "fmi3GetBoolean", valueReferences, nValueReferences, values,
                         nValues))
        return fmi3Error;
    ModelInstance *view = initialView(comp), *from = view ? view : comp;
    fmi3Status status = fmi3OK;
    for (size_t i = 0; i < nValueReferences && status == fmi3OK; i++) {
        bool v;
        if (getBoolean(from, valueReferences[i], &v) != OK) status = fmi3Error;
        else values[i] = v;
    }
    free(view);
    return status;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    CHECK("fmi3SetBoolean", MASK_fmi3SetValue);
    if (!scalarArguments(comp, "fmi3SetBoolean", valueReferences, nValueReferences, values,
                         nValues))
        return fmi3Error;
    SimState *saved = stateBeforeSet(comp, nValueReferences);
    fmi3Status status = fmi3OK;
    for (size_t i = 0; i < nValueReferences && status == fmi3OK; i++)
        if (!settable(comp, "fmi3SetBoolean", valueReferences[i]) ||
            setBoolean(comp, valueReferences[i], values[i]) != OK)
            status = fmi3Error;
    endSet(comp, saved, status != fmi3OK);
    return status;
}
#endif

/* The types the model has no variables of: an empty list is fine, any reference is refused. */
static fmi3Status noVariables(ModelInstance *comp, const char *function, const char *type,
                              size_t nValueReferences) {
    if (nValueReferences == 0) return fmi3OK;
    logError(comp, "%s: the model has no %s variables", function, type);
    return fmi3Error;
}

#define NO_VARIABLES_GET(TYPE)                                                               \
    fmi3Status fmi3Get##TYPE(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                             size_t nValueReferences, fmi3##TYPE values[], size_t nValues) {  \
        (void)valueReferences;                                                               \
        (void)values;                                                                        \
        (void)nValues;                                                                       \
        CHECK("fmi3Get" #TYPE, MASK_fmi3GetValue);                                           \
        return noVariables(comp, "fmi3Get" #TYPE, #TYPE, nValueReferences);                  \
    }
#define NO_VARIABLES_SET(TYPE)                                                               \
    fmi3Status fmi3Set##TYPE(fmi3Instance instance, const fmi3ValueReference valueReferences[], \
                             size_t nValueReferences, const fmi3##TYPE values[],              \
                             size_t nValues) {                                               \
        (void)valueReferences;                                                               \
        (void)values;                                                                        \
        (void)nValues;                                                                       \
        CHECK("fmi3Set" #TYPE, MASK_fmi3SetValue);                                           \
        return noVariables(comp, "fmi3Set" #TYPE, #TYPE, nValueReferences);                  \
    }

NO_VARIABLES_GET(Float32)
NO_VARIABLES_GET(Int8)
NO_VARIABLES_GET(UInt8)
NO_VARIABLES_GET(Int16)
NO_VARIABLES_GET(UInt16)
NO_VARIABLES_GET(UInt32)
NO_VARIABLES_GET(Int64)
NO_VARIABLES_GET(UInt64)
#ifndef HAS_BOOLEAN_VARIABLES
NO_VARIABLES_GET(Boolean)
#endif
NO_VARIABLES_GET(String)
NO_VARIABLES_SET(Float32)
NO_VARIABLES_SET(Int8)
NO_VARIABLES_SET(UInt8)
NO_VARIABLES_SET(Int16)
NO_VARIABLES_SET(UInt16)
NO_VARIABLES_SET(UInt32)
NO_VARIABLES_SET(Int64)
NO_VARIABLES_SET(UInt64)
#ifndef HAS_BOOLEAN_VARIABLES
NO_VARIABLES_SET(Boolean)
#endif
NO_VARIABLES_SET(String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues) {
    (void)valueReferences;
    (void)valueSizes;
    (void)values;
    (void)nValues;
    CHECK("fmi3GetBinary", MASK_fmi3GetValue);
    return noVariables(comp, "fmi3GetBinary", "Binary", nValueReferences);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    (void)valueReferences;
    (void)valueSizes;
    (void)values;
    (void)nValues;
    CHECK("fmi3SetBinary", MASK_fmi3SetValue);
    return noVariables(comp, "fmi3SetBinary", "Binary", nValueReferences);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[]) {
    (void)valueReferences;
    (void)values;
    CHECK("fmi3GetClock", MASK_fmi3GetValue);
    return noVariables(comp, "fmi3GetClock", "Clock", nValueReferences);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[]) {
    (void)valueReferences;
    (void)values;
    CHECK("fmi3SetClock", MASK_fmi3SetValue);
    return noVariables(comp, "fmi3SetClock", "Clock", nValueReferences);
}

/* ---- not provided: dependencies, partial derivatives, configuration, clocks ---- */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance,
                                               fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference;
    (void)nDependencies;
    UNSUPPORTED("fmi3GetNumberOfVariableDependencies", "variable dependencies are not provided");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent;
    (void)elementIndicesOfDependent;
    (void)independents;
    (void)elementIndicesOfIndependents;
    (void)dependencyKinds;
    (void)nDependencies;
    UNSUPPORTED("fmi3GetVariableDependencies", "variable dependencies are not provided");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    UNSUPPORTED("fmi3GetDirectionalDerivative",
                "not provided (providesDirectionalDerivatives=false)");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns;
    (void)nUnknowns;
    (void)knowns;
    (void)nKnowns;
    (void)seed;
    (void)nSeed;
    (void)sensitivity;
    (void)nSensitivity;
    UNSUPPORTED("fmi3GetAdjointDerivative", "not provided (providesAdjointDerivatives=false)");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    UNSUPPORTED("fmi3EnterConfigurationMode", "the model has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    UNSUPPORTED("fmi3ExitConfigurationMode", "the model has no structural parameters");
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    (void)qualifiers;
    UNSUPPORTED("fmi3GetIntervalDecimal", "the model has no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance,
                                   const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    (void)qualifiers;
    UNSUPPORTED("fmi3GetIntervalFraction", "the model has no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    UNSUPPORTED("fmi3GetShiftDecimal", "the model has no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    UNSUPPORTED("fmi3GetShiftFraction", "the model has no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)intervals;
    UNSUPPORTED("fmi3SetIntervalDecimal", "the model has no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance,
                                   const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    UNSUPPORTED("fmi3SetIntervalFraction", "the model has no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)shifts;
    UNSUPPORTED("fmi3SetShiftDecimal", "the model has no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)counters;
    (void)resolutions;
    UNSUPPORTED("fmi3SetShiftFraction", "the model has no clocks");
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference;
    (void)activationTime;
    UNSUPPORTED("fmi3ActivateModelPartition", "scheduled execution is not provided");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance,
                                    const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues) {
    (void)valueReferences;
    (void)nValueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    UNSUPPORTED("fmi3GetOutputDerivatives",
                "output derivatives are not provided (maxOutputDerivativeOrder=0)");
}

/* ---- FMU state ---- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    CHECK("fmi3GetFMUState", MASK_fmi3FMUState);
    if (!FMUState) return fmi3Error;
    SimState *copy = *FMUState ? (SimState *)*FMUState : (SimState *)malloc(sizeof(SimState));
    if (!copy) return fmi3Error;
    *copy = comp->s;
    *FMUState = copy;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    CHECK("fmi3SetFMUState", MASK_fmi3FMUState);
    if (!FMUState) {
        logError(comp, "fmi3SetFMUState: null state");
        return fmi3Error;
    }
    const char *problem = stateProblem(comp, (const SimState *)FMUState);
    if (problem) {
        logError(comp, "fmi3SetFMUState: not a state of this FMU (%s); the instance is left as "
                 "it was", problem);
        return fmi3Error;
    }
    comp->s = *(SimState *)FMUState;
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    CHECK("fmi3FreeFMUState", MASK_fmi3FMUState);
    if (FMUState) {
        free(*FMUState);
        *FMUState = NULL;
    }
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    (void)FMUState;
    CHECK("fmi3SerializedFMUStateSize", MASK_fmi3FMUState);
    if (!size) return fmi3Error;
    *size = sizeof(SerialHeader) + sizeof(SimState);
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    CHECK("fmi3SerializeFMUState", MASK_fmi3FMUState);
    if (!FMUState || !serializedState || size != sizeof(SerialHeader) + sizeof(SimState)) {
        logError(comp, "fmi3SerializeFMUState: bad state or buffer size %zu (expected %zu)", size,
                 sizeof(SerialHeader) + sizeof(SimState));
        return fmi3Error;
    }
    SerialHeader header = {SERIAL_MAGIC, (uint32_t)sizeof(SimState)};
    memcpy(serializedState, &header, sizeof header);
    memcpy(serializedState + sizeof header, FMUState, sizeof(SimState));
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    CHECK("fmi3DeserializeFMUState", MASK_fmi3FMUState);
    SerialHeader header;
    if (!serializedState || !FMUState || size != sizeof header + sizeof(SimState)) {
        logError(comp, "fmi3DeserializeFMUState: %zu bytes, expected %zu", size,
                 sizeof header + sizeof(SimState));
        return fmi3Error;
    }
    memcpy(&header, serializedState, sizeof header);
    if (header.magic != SERIAL_MAGIC || header.size != sizeof(SimState)) {
        logError(comp, "fmi3DeserializeFMUState: not a state of this FMU build");
        return fmi3Error;
    }
    SimState *state = checkedStateCopy(comp, "fmi3DeserializeFMUState", serializedState + sizeof header,
                                       (SimState *)*FMUState); /* into the state given, if any */
    if (!state) return fmi3Error;
    *FMUState = state;
    return fmi3OK;
}

/* ---- model exchange (and event mode) ---- */

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    CHECK("fmi3EvaluateDiscreteStates", MASK_fmi3EvaluateDiscreteStates);
    return fmi3OK; /* no clocked partitions: nothing to evaluate */
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    CHECK("fmi3UpdateDiscreteStates", MASK_fmi3UpdateDiscreteStates);
    if (!discreteStatesNeedUpdate || !terminateSimulation || !nominalsOfContinuousStatesChanged ||
        !valuesOfContinuousStatesChanged || !nextEventTimeDefined || !nextEventTime) {
        logError(comp, "fmi3UpdateDiscreteStates: null output argument");
        return fmi3Error;
    }
    eventUpdate(comp);
    *discreteStatesNeedUpdate = comp->s.newDiscreteStatesNeeded;
    *terminateSimulation = comp->s.terminateSimulation;
    *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = comp->s.valuesChanged;
    *nextEventTimeDefined = comp->s.nextEventTimeDefined;
    *nextEventTime = comp->s.nextEventTimeDefined ? comp->s.nextEventTime : 0.0;
    return fmi3OK;
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    CHECK("fmi3EnterContinuousTimeMode", MASK_fmi3EnterContinuousTimeMode);
    if (comp->type != ModelExchange) {
        logError(comp, "fmi3EnterContinuousTimeMode: instance was instantiated for co-simulation");
        return fmi3Error;
    }
    comp->s.state = ContinuousTimeMode;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi3CompletedIntegratorStep", MASK_fmi3CompletedIntegratorStep);
    if (!enterEventMode || !terminateSimulation) return fmi3Error;
    completedIntegratorStep(comp);
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    CHECK("fmi3SetTime", MASK_fmi3SetTime);
    if (!isfinite(time)) {
        logError(comp, "fmi3SetTime: time %g is not finite", time);
        return fmi3Error;
    }
    comp->s.time = time;
    return fmi3OK;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    CHECK("fmi3SetContinuousStates", MASK_fmi3SetContinuousStates);
    if (nContinuousStates != NX || !continuousStates) {
        logError(comp, "fmi3SetContinuousStates: nContinuousStates = %zu, expected %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    return setContinuousStates(comp, continuousStates, nContinuousStates) == OK ? fmi3OK
                                                                                : fmi3Error;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    CHECK("fmi3GetContinuousStateDerivatives", MASK_fmi3GetDerivatives);
    if (nContinuousStates != NX || !derivatives) {
        logError(comp, "fmi3GetContinuousStateDerivatives: nContinuousStates = %zu, expected %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    /* in Initialization Mode (allowed there) from what the knowns set so far give, as the get
     * of der(...) does: the instance itself is not initialized yet */
    ModelInstance *view = initialView(comp);
    getDerivatives(view ? view : comp, derivatives, nContinuousStates);
    free(view);
    return fmi3OK;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    (void)eventIndicators;
    CHECK("fmi3GetEventIndicators", MASK_fmi3GetDerivatives);
    if (nEventIndicators != NZ) {
        logError(comp, "fmi3GetEventIndicators: nEventIndicators = %zu, expected %d",
                 nEventIndicators, NZ);
        return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    CHECK("fmi3GetContinuousStates", MASK_fmi3GetDerivatives);
    if (nContinuousStates != NX || !continuousStates) {
        logError(comp, "fmi3GetContinuousStates: nContinuousStates = %zu, expected %d",
                 nContinuousStates, NX);
        return fmi3Error;
    }
    getContinuousStates(comp, continuousStates, nContinuousStates);
    return fmi3OK;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    CHECK("fmi3GetNominalsOfContinuousStates", MASK_fmi3GetDerivatives | Instantiated);
    if (nContinuousStates != NX || !nominals) return fmi3Error;
    getNominals(comp, nominals, nContinuousStates);
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    CHECK("fmi3GetNumberOfEventIndicators", MASK_fmi3GetNumbers);
    if (!nEventIndicators) return fmi3Error;
    *nEventIndicators = NZ;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    CHECK("fmi3GetNumberOfContinuousStates", MASK_fmi3GetNumbers);
    if (!nContinuousStates) return fmi3Error;
    *nContinuousStates = NX;
    return fmi3OK;
}

/* ---- co-simulation ---- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    CHECK("fmi3EnterStepMode", MASK_fmi3EnterStepMode);
    if (comp->type != CoSimulation) {
        logError(comp, "fmi3EnterStepMode: instance was instantiated for model exchange");
        return fmi3Error;
    }
    comp->s.state = StepMode;
    return fmi3OK;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi3DoStep", MASK_fmi3DoStep);
    if (comp->type != CoSimulation) {
        logError(comp, "fmi3DoStep: instance was instantiated for model exchange");
        return fmi3Error;
    }
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime) {
        logError(comp, "fmi3DoStep: null output argument");
        return fmi3Error;
    }
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = comp->s.time;
    double tol = 1e-9 * (fabs(comp->s.time) > 1.0 ? fabs(comp->s.time) : 1.0);
    if (!(fabs(currentCommunicationPoint - comp->s.time) <= tol)) {
        logError(comp, "fmi3DoStep: communication point %.17g does not match the FMU time %.17g",
                 currentCommunicationPoint, comp->s.time);
        return fmi3Error;
    }
    if (pastStopTime(comp, "fmi3DoStep", comp->s.time, communicationStepSize)) return fmi3Error;
    if (doStep(comp, communicationStepSize) != OK) return fmi3Error;
    *lastSuccessfulTime = comp->s.time;
    return fmi3OK;
}
