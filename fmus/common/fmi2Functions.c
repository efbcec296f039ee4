/* FMI 2.0 entry points over the FMI-neutral model interface (model.h), in the style of the
 * Modelica Reference FMUs: every entry point checks the call against the mask of the states in
 * which it is allowed and logs an illegal call sequence instead of crashing.  An FMU state is a
 * copy of the instance's SimState; its serialisation is a header plus those bytes.
 *
 * A refused value or step returns fmi2Error, logs why and leaves the instance as it was, so a
 * master may go on (or restore a saved state).
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

#define ALL_STATES (StartAndEnd | Instantiated | InitializationMode | EventMode | \
                    ContinuousTimeMode | StepComplete | StepInProgress | StepFailed | \
                    StepCanceled | Terminated | ErrorState | FatalState)
#define MASK_fmi2SetDebugLogging (ALL_STATES & ~(StartAndEnd | FatalState))
#define MASK_fmi2FreeInstance (ALL_STATES & ~(StartAndEnd | StepInProgress | FatalState))
#define MASK_fmi2SetupExperiment Instantiated
#define MASK_fmi2EnterInitializationMode Instantiated
#define MASK_fmi2ExitInitializationMode InitializationMode
#define MASK_fmi2Terminate (EventMode | ContinuousTimeMode | StepComplete | StepFailed)
#define MASK_fmi2Reset MASK_fmi2FreeInstance
#define MASK_fmi2GetValue (InitializationMode | EventMode | ContinuousTimeMode | StepComplete | \
                           StepFailed | StepCanceled | Terminated | ErrorState)
#define MASK_fmi2SetValue (Instantiated | InitializationMode | EventMode | ContinuousTimeMode | \
                           StepComplete)
#define MASK_fmi2FMUstate MASK_fmi2FreeInstance
#define MASK_fmi2EnterEventMode (EventMode | ContinuousTimeMode)
#define MASK_fmi2NewDiscreteStates EventMode
#define MASK_fmi2EnterContinuousTimeMode EventMode
#define MASK_fmi2CompletedIntegratorStep ContinuousTimeMode
#define MASK_fmi2SetTime (EventMode | ContinuousTimeMode)
#define MASK_fmi2SetContinuousStates ContinuousTimeMode
#define MASK_fmi2GetEventIndicators (InitializationMode | EventMode | ContinuousTimeMode | \
                                     Terminated | ErrorState)
#define MASK_fmi2GetContinuousStates MASK_fmi2GetEventIndicators
#define MASK_fmi2GetDerivatives (EventMode | ContinuousTimeMode | Terminated | ErrorState)
#define MASK_fmi2GetNominals (Instantiated | EventMode | ContinuousTimeMode | Terminated | \
                              ErrorState)
#define MASK_fmi2DoStep StepComplete
#define MASK_fmi2GetStatus (StepComplete | StepInProgress | StepFailed | Terminated)

#define SERIAL_MAGIC 0x707a7453u /* "Stzp" */
#define LOG_MESSAGE_SIZE 512

typedef struct {
    uint32_t magic;
    uint32_t size;
} SerialHeader;

typedef struct {
    ModelInstance instance;
    fmi2CallbackFunctions callbacks;
} Fmi2Instance;

/* ---- logging ---- */

/* The FMI 2 logger takes a printf format and arguments.  The message is passed as the format
 * with every '%' doubled and no arguments, so a logger that formats (a C master, fmpy's
 * proxy) and a plain callback that cannot read variadic arguments (a Python ctypes function)
 * both receive the text; the latter sees "%%" for "%". */
static void fmi2Log(void *environment, const char *instanceName, Status status,
                    const char *category, const char *message) {
    Fmi2Instance *w = (Fmi2Instance *)environment;
    if (!w || !w->callbacks.logger) return;
    char format[2 * LOG_MESSAGE_SIZE + 1];
    size_t j = 0;
    for (size_t i = 0; message[i] != '\0' && j + 2 < sizeof format; i++) {
        if (message[i] == '%') format[j++] = '%';
        format[j++] = message[i];
    }
    format[j] = '\0';
    w->callbacks.logger(w->callbacks.componentEnvironment, instanceName, (fmi2Status)status,
                        category, format);
}

static void logV(ModelInstance *comp, Status status, const char *category, const char *format,
                 va_list args) {
    char message[LOG_MESSAGE_SIZE];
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
    ModelInstance *comp = (ModelInstance *)c;                                 \
    if (!comp) return fmi2Error;                                              \
    if (!allowed(comp, function, mask)) return fmi2Error

/* ---- common functions ---- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    CHECK("fmi2SetDebugLogging", MASK_fmi2SetDebugLogging);
    return setDebugLogging(comp, "fmi2SetDebugLogging", loggingOn, nCategories, categories) == OK
               ? fmi2OK : fmi2Error;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    if (!instanceName || !fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "fmi2Instantiate: wrong GUID %s, expected %s",
                              fmuGUID ? fmuGUID : "(null)", INSTANTIATION_TOKEN);
        return NULL;
    }
#ifdef CO_SIMULATION_ONLY
    if (fmuType != fmi2CoSimulation) {
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "fmi2Instantiate: this FMU implements "
                              "co-simulation only (fmuType %d)", (int)fmuType);
        return NULL;
    }
#endif
    Fmi2Instance *w = (Fmi2Instance *)calloc(1, sizeof(Fmi2Instance));
    if (!w) return NULL;
    char *name = (char *)malloc(strlen(instanceName) + 1);
    if (!name) {
        free(w);
        return NULL;
    }
    strcpy(name, instanceName);
    if (functions) w->callbacks = *functions;
    ModelInstance *comp = &w->instance;
    comp->instanceName = name;
    comp->type = fmuType == fmi2ModelExchange ? ModelExchange : CoSimulation;
    comp->environment = w;
    comp->log = fmi2Log;
    comp->loggingOn = loggingOn;
    comp->logCategories = LOG_ALL;
    comp->stopTime = INFINITY;
    setStartValues(comp);
    comp->s.time = 0.0;
    comp->s.state = Instantiated;
    return comp;
}

void fmi2FreeInstance(fmi2Component c) {
    ModelInstance *comp = (ModelInstance *)c;
    if (!comp || !allowed(comp, "fmi2FreeInstance", MASK_fmi2FreeInstance)) return;
    free((void *)comp->instanceName);
    free(comp->environment); /* the Fmi2Instance that holds comp */
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    CHECK("fmi2SetupExperiment", MASK_fmi2SetupExperiment);
    if (!isfinite(startTime)) {
        logError(comp, "fmi2SetupExperiment: start time %g is not finite", startTime);
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        logError(comp, "fmi2SetupExperiment: stop time %g before the start time %g", stopTime,
                 startTime);
        return fmi2Error;
    }
    comp->s.time = startTime;
    comp->stopTime = stopTimeDefined ? stopTime : INFINITY;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    CHECK("fmi2EnterInitializationMode", MASK_fmi2EnterInitializationMode);
    comp->s.state = InitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    CHECK("fmi2ExitInitializationMode", MASK_fmi2ExitInitializationMode);
    if (validateParameters(comp) != OK) return fmi2Error; /* stays in initialization mode */
    if (initializeModel(comp) != OK) return fmi2Error;    /* the same (it logged why) */
    comp->s.state = comp->type == ModelExchange ? EventMode : StepComplete;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    CHECK("fmi2Terminate", MASK_fmi2Terminate);
    comp->s.state = Terminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    CHECK("fmi2Reset", MASK_fmi2Reset);
    setStartValues(comp);
    memset(&comp->s, 0, sizeof comp->s);
    setStartValues(comp);
    comp->stopTime = INFINITY; /* until the next fmi2SetupExperiment */
    comp->s.state = Instantiated;
    return fmi2OK;
}

/* ---- getters and setters ---- */

static bool settable(ModelInstance *comp, const char *function, fmi2ValueReference vr) {
    if (isInput(vr) || (comp->s.state & (Instantiated | InitializationMode))) return true;
    logError(comp, "%s: value reference %u is not an input: it can be set only before "
             "fmi2ExitInitializationMode, and only if it is a parameter or has a start value",
             function, (unsigned)vr);
    return false;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    CHECK("fmi2GetReal", MASK_fmi2GetValue);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    ModelInstance *view = initialView(comp), *from = view ? view : comp;
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr && status == fmi2OK; i++)
        if (getFloat64(from, vr[i], &value[i]) != OK) status = fmi2Error;
    free(view);
    return status;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    CHECK("fmi2GetInteger", MASK_fmi2GetValue);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    ModelInstance *view = initialView(comp), *from = view ? view : comp;
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr && status == fmi2OK; i++) {
        int32_t v;
        if (getInt32(from, vr[i], &v) != OK) status = fmi2Error;
        else value[i] = v;
    }
    free(view);
    return status;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    CHECK("fmi2GetBoolean", MASK_fmi2GetValue);
    if (nvr == 0) return fmi2OK;
#ifdef HAS_BOOLEAN_VARIABLES
    if (!vr || !value) return fmi2Error;
    ModelInstance *view = initialView(comp), *from = view ? view : comp;
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr && status == fmi2OK; i++) {
        bool v;
        if (getBoolean(from, vr[i], &v) != OK) status = fmi2Error;
        else value[i] = v ? fmi2True : fmi2False;
    }
    free(view);
    return status;
#else
    (void)vr;
    (void)value;
    logError(comp, "fmi2GetBoolean: the model has no Boolean variables");
    return fmi2Error;
#endif
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)vr;
    (void)value;
    CHECK("fmi2GetString", MASK_fmi2GetValue);
    if (nvr == 0) return fmi2OK;
    logError(comp, "fmi2GetString: the model has no String variables");
    return fmi2Error;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    CHECK("fmi2SetReal", MASK_fmi2SetValue);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    SimState *saved = stateBeforeSet(comp, nvr);
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr && status == fmi2OK; i++)
        if (!settable(comp, "fmi2SetReal", vr[i]) || setFloat64(comp, vr[i], value[i]) != OK)
            status = fmi2Error;
    endSet(comp, saved, status != fmi2OK);
    return status;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    CHECK("fmi2SetInteger", MASK_fmi2SetValue);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    SimState *saved = stateBeforeSet(comp, nvr);
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr && status == fmi2OK; i++)
        if (!settable(comp, "fmi2SetInteger", vr[i]) || setInt32(comp, vr[i], value[i]) != OK)
            status = fmi2Error;
    endSet(comp, saved, status != fmi2OK);
    return status;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    CHECK("fmi2SetBoolean", MASK_fmi2SetValue);
    if (nvr == 0) return fmi2OK;
#ifdef HAS_BOOLEAN_VARIABLES
    if (!vr || !value) return fmi2Error;
    SimState *saved = stateBeforeSet(comp, nvr);
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr && status == fmi2OK; i++)
        if (!settable(comp, "fmi2SetBoolean", vr[i]) ||
            setBoolean(comp, vr[i], value[i] != fmi2False) != OK)
            status = fmi2Error;
    endSet(comp, saved, status != fmi2OK);
    return status;
#else
    (void)vr;
    (void)value;
    logError(comp, "fmi2SetBoolean: the model has no Boolean variables");
    return fmi2Error;
#endif
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)vr;
    (void)value;
    CHECK("fmi2SetString", MASK_fmi2SetValue);
    if (nvr == 0) return fmi2OK;
    logError(comp, "fmi2SetString: the model has no String variables");
    return fmi2Error;
}

/* ---- FMU state ---- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    CHECK("fmi2GetFMUstate", MASK_fmi2FMUstate);
    if (!FMUstate) return fmi2Error;
    SimState *copy = *FMUstate ? (SimState *)*FMUstate : (SimState *)malloc(sizeof(SimState));
    if (!copy) return fmi2Error;
    *copy = comp->s;
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    CHECK("fmi2SetFMUstate", MASK_fmi2FMUstate);
    if (!FMUstate) {
        logError(comp, "fmi2SetFMUstate: null state");
        return fmi2Error;
    }
    const char *problem = stateProblem(comp, (const SimState *)FMUstate);
    if (problem) {
        logError(comp, "fmi2SetFMUstate: not a state of this FMU (%s); the instance is left as "
                 "it was", problem);
        return fmi2Error;
    }
    comp->s = *(SimState *)FMUstate;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    CHECK("fmi2FreeFMUstate", MASK_fmi2FMUstate);
    if (FMUstate) {
        free(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    CHECK("fmi2SerializedFMUstateSize", MASK_fmi2FMUstate);
    if (!size) return fmi2Error;
    *size = sizeof(SerialHeader) + sizeof(SimState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size) {
    CHECK("fmi2SerializeFMUstate", MASK_fmi2FMUstate);
    if (!FMUstate || !serializedState || size != sizeof(SerialHeader) + sizeof(SimState)) {
        logError(comp, "fmi2SerializeFMUstate: bad state or buffer size %zu (expected %zu)", size,
                 sizeof(SerialHeader) + sizeof(SimState));
        return fmi2Error;
    }
    SerialHeader header = {SERIAL_MAGIC, (uint32_t)sizeof(SimState)};
    memcpy(serializedState, &header, sizeof header);
    memcpy(serializedState + sizeof header, FMUstate, sizeof(SimState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    CHECK("fmi2DeSerializeFMUstate", MASK_fmi2FMUstate);
    SerialHeader header;
    if (!serializedState || !FMUstate || size != sizeof header + sizeof(SimState)) {
        logError(comp, "fmi2DeSerializeFMUstate: %zu bytes, expected %zu", size,
                 sizeof header + sizeof(SimState));
        return fmi2Error;
    }
    memcpy(&header, serializedState, sizeof header);
    if (header.magic != SERIAL_MAGIC || header.size != sizeof(SimState)) {
        logError(comp, "fmi2DeSerializeFMUstate: not a state of this FMU build");
        return fmi2Error;
    }
    SimState *state = checkedStateCopy(comp, "fmi2DeSerializeFMUstate", serializedState + sizeof header,
                                       (SimState *)*FMUstate); /* into the state given, if any */
    if (!state) return fmi2Error;
    *FMUstate = state;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    CHECK("fmi2GetDirectionalDerivative", MASK_fmi2GetValue);
    logError(comp, "fmi2GetDirectionalDerivative is not provided "
             "(providesDirectionalDerivative=false)");
    return fmi2Error;
}

/* ---- model exchange ---- */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    CHECK("fmi2EnterEventMode", MASK_fmi2EnterEventMode);
    comp->s.state = EventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    CHECK("fmi2NewDiscreteStates", MASK_fmi2NewDiscreteStates);
    if (!eventInfo) return fmi2Error;
    eventUpdate(comp);
    eventInfo->newDiscreteStatesNeeded = comp->s.newDiscreteStatesNeeded;
    eventInfo->terminateSimulation = comp->s.terminateSimulation;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = comp->s.valuesChanged;
    eventInfo->nextEventTimeDefined = comp->s.nextEventTimeDefined;
    eventInfo->nextEventTime = comp->s.nextEventTime;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    CHECK("fmi2EnterContinuousTimeMode", MASK_fmi2EnterContinuousTimeMode);
    comp->s.state = ContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi2CompletedIntegratorStep", MASK_fmi2CompletedIntegratorStep);
    if (!enterEventMode || !terminateSimulation) return fmi2Error;
    completedIntegratorStep(comp);
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    CHECK("fmi2SetTime", MASK_fmi2SetTime);
    if (!isfinite(time)) {
        logError(comp, "fmi2SetTime: time %g is not finite", time);
        return fmi2Error;
    }
    comp->s.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    CHECK("fmi2SetContinuousStates", MASK_fmi2SetContinuousStates);
    if (nx != NX || !x) {
        logError(comp, "fmi2SetContinuousStates: nx = %zu, expected %d", nx, NX);
        return fmi2Error;
    }
    return setContinuousStates(comp, x, nx) == OK ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    CHECK("fmi2GetDerivatives", MASK_fmi2GetDerivatives);
    if (nx != NX || !derivatives) {
        logError(comp, "fmi2GetDerivatives: nx = %zu, expected %d", nx, NX);
        return fmi2Error;
    }
    getDerivatives(comp, derivatives, nx);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators;
    CHECK("fmi2GetEventIndicators", MASK_fmi2GetEventIndicators);
    if (ni != NZ) {
        logError(comp, "fmi2GetEventIndicators: ni = %zu, expected %d", ni, NZ);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    CHECK("fmi2GetContinuousStates", MASK_fmi2GetContinuousStates);
    if (nx != NX || !x) {
        logError(comp, "fmi2GetContinuousStates: nx = %zu, expected %d", nx, NX);
        return fmi2Error;
    }
    getContinuousStates(comp, x, nx);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    CHECK("fmi2GetNominalsOfContinuousStates", MASK_fmi2GetNominals);
    if (nx != NX || !x_nominal) return fmi2Error;
    getNominals(comp, x_nominal, nx);
    return fmi2OK;
}

/* ---- co-simulation ---- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    CHECK("fmi2SetRealInputDerivatives", MASK_fmi2SetValue);
    logError(comp, "fmi2SetRealInputDerivatives: input derivatives are not supported "
             "(the input is held constant over a step)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    CHECK("fmi2GetRealOutputDerivatives", MASK_fmi2GetValue);
    logError(comp, "fmi2GetRealOutputDerivatives: output derivatives are not supported");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi2DoStep", MASK_fmi2DoStep);
    if (comp->type != CoSimulation) {
        logError(comp, "fmi2DoStep: instance was instantiated for model exchange");
        return fmi2Error;
    }
    double tol = 1e-9 * (fabs(comp->s.time) > 1.0 ? fabs(comp->s.time) : 1.0);
    if (!(fabs(currentCommunicationPoint - comp->s.time) <= tol)) {
        logError(comp, "fmi2DoStep: communication point %.17g does not match the FMU time %.17g",
                 currentCommunicationPoint, comp->s.time);
        return fmi2Error;
    }
    if (pastStopTime(comp, "fmi2DoStep", comp->s.time, communicationStepSize)) return fmi2Error;
    return doStep(comp, communicationStepSize) == OK ? fmi2OK : fmi2Error;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    CHECK("fmi2CancelStep", StepInProgress);
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    CHECK("fmi2GetStatus", MASK_fmi2GetStatus);
    return fmi2Discard; /* no asynchronous steps: nothing to report, as the other status gets */
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    CHECK("fmi2GetRealStatus", MASK_fmi2GetStatus);
    if (s == fmi2LastSuccessfulTime && value) {
        *value = comp->s.time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    CHECK("fmi2GetIntegerStatus", MASK_fmi2GetStatus);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)s;
    (void)value;
    CHECK("fmi2GetBooleanStatus", MASK_fmi2GetStatus);
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    CHECK("fmi2GetStringStatus", MASK_fmi2GetStatus);
    return fmi2Discard;
}
