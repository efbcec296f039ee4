/* The FMI-neutral model interface, in the style of the Modelica Reference FMUs.
 *
 * A model (config.h + model.c) knows nothing of FMI calling conventions: it provides start
 * values, parameter checks, get/set by value reference, continuous states and derivatives,
 * a time-event update and a co-simulation step.  fmi2Functions.c (and later fmi3Functions.c)
 * map the FMI entry points onto these, check the calling sequence and log illegal calls.
 *
 * The copyable part of an instance is SimState (time, mode, model data, counters), so an FMU
 * state is one struct copy and its serialisation is its bytes behind a small header.
 */
#ifndef COSIM_MODEL_H
#define COSIM_MODEL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "config.h"

/* Every model-level function is internal to the FMU's shared library.  Two FMUs built from
 * these sources define the same names (doStep, logError, ...); if one library is loaded with
 * RTLD_GLOBAL (as some C++ masters do), the other's calls would otherwise bind to the first
 * one's functions and corrupt memory.  Only the fmi2* / fmi3* entry points, declared with
 * FMI2_Export / FMI3_Export in the FMI headers, are exported. */
#if defined(__GNUC__) && __GNUC__ >= 4
#pragma GCC visibility push(hidden)
#endif

typedef enum { OK, Warning, Discard, Error, Fatal } Status;

typedef enum { ModelExchange, CoSimulation } InterfaceType;

typedef enum {
    StartAndEnd        = 1 << 0,
    Instantiated       = 1 << 1,
    InitializationMode = 1 << 2,
    EventMode          = 1 << 3,
    ContinuousTimeMode = 1 << 4,
    StepComplete       = 1 << 5,
    StepInProgress     = 1 << 6,
    StepFailed         = 1 << 7,
    StepCanceled       = 1 << 8,
    Terminated         = 1 << 9,
    ErrorState         = 1 << 10,
    FatalState         = 1 << 11
} ModelState;

typedef void (*LogFunction)(void *environment, const char *instanceName, Status status,
                            const char *category, const char *message);

/* Everything that an FMU state saves: a plain struct without pointers. */
typedef struct {
    double time;
    ModelState state;
    bool newDiscreteStatesNeeded;
    bool terminateSimulation;
    bool valuesChanged;
    bool nextEventTimeDefined;
    double nextEventTime;
    ModelData data;
} SimState;

typedef struct {
    const char *instanceName;
    InterfaceType type;
    void *environment;
    LogFunction log;
    bool loggingOn;
    unsigned logCategories; /* LOG_EVENTS | LOG_STATUS_ERROR: those setDebugLogging named */
    double stopTime;        /* the experiment's stop time when defined, else INFINITY */
    SimState s;
} ModelInstance;

/* model.c */
void setStartValues(ModelInstance *comp);
Status validateParameters(ModelInstance *comp); /* at the end of initialization mode */
Status initializeModel(ModelInstance *comp);    /* after validateParameters */
Status getFloat64(ModelInstance *comp, ValueReference vr, double *value);
Status setFloat64(ModelInstance *comp, ValueReference vr, double value);
Status getInt32(ModelInstance *comp, ValueReference vr, int32_t *value);
Status setInt32(ModelInstance *comp, ValueReference vr, int32_t value);
#ifdef HAS_BOOLEAN_VARIABLES /* config.h of a model with Boolean variables */
Status getBoolean(ModelInstance *comp, ValueReference vr, bool *value);
Status setBoolean(ModelInstance *comp, ValueReference vr, bool value);
#endif
bool isInput(ValueReference vr);
void getContinuousStates(ModelInstance *comp, double x[], size_t nx);
Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx);
void getDerivatives(ModelInstance *comp, double dx[], size_t nx);
void getNominals(ModelInstance *comp, double nominals[], size_t nx);
void eventUpdate(ModelInstance *comp);         /* ME: time events (plant redraw) */
void completedIntegratorStep(ModelInstance *comp);
Status doStep(ModelInstance *comp, double h);  /* CS: one communication step of size h */
/* NULL when the discrete state of comp (its indices into arrays, its counters) could be one
 * of a run of this model, else what is wrong: checked before a given FMU state is used */
const char *discreteStateProblem(const ModelInstance *comp);

/* fmi*Functions.c */
void logError(ModelInstance *comp, const char *format, ...);
void logEvent(ModelInstance *comp, const char *format, ...);

#if defined(__GNUC__) && __GNUC__ >= 4
#pragma GCC visibility pop
#endif


/* ---- shared by fmi2Functions.c and fmi3Functions.c ---- */

#include <math.h>
#include <stdlib.h>
#include <string.h>

/* the log categories of the model descriptions */
#define LOG_EVENTS 1u
#define LOG_STATUS_ERROR 2u
#define LOG_ALL (LOG_EVENTS | LOG_STATUS_ERROR)

/* setDebugLogging, FMI 2 and 3 alike: with categories named only those are logged (FMI), with
 * none named all of them; a name that is not a category of the model descriptions is refused
 * and the settings kept (an unknown name used to turn every message off, the errors too). */
static inline Status setDebugLogging(ModelInstance *comp, const char *function, bool loggingOn,
                                     size_t n, const char *const names[]) {
    unsigned mask = LOG_ALL;
    if (n > 0 && names) {
        mask = 0;
        for (size_t i = 0; i < n; i++) {
            if (names[i] && strcmp(names[i], "logEvents") == 0) {
                mask |= LOG_EVENTS;
            } else if (names[i] && strcmp(names[i], "logStatusError") == 0) {
                mask |= LOG_STATUS_ERROR;
            } else {
                logError(comp, "%s: category \"%s\" refused: expected logEvents or "
                         "logStatusError; the settings are kept", function,
                         names[i] ? names[i] : "(null)");
                return Error;
            }
        }
    }
    comp->loggingOn = loggingOn;
    comp->logCategories = mask;
    return OK;
}

/* In Initialization Mode a get returns what the knowns set so far give (FMI's initial unknowns:
 * the redraw's plant index, the controller's model, a compensating controller's v(0)): a scratch
 * copy of the instance runs validateParameters and initializeModel, logging nothing, and is read
 * instead; the instance itself is not changed.  NULL: read the instance (another state, or
 * parameters that do not validate yet).  free() the result. */
static inline ModelInstance *initialView(const ModelInstance *comp) {
    if (comp->s.state != InitializationMode) return NULL;
    ModelInstance *view = (ModelInstance *)malloc(sizeof *view);
    if (!view) return NULL;
    *view = *comp;
    view->log = NULL;
    if (validateParameters(view) != OK || initializeModel(view) != OK) {
        free(view);
        return NULL;
    }
    view->log = comp->log;
    return view;
}

/* An FMU state given to setFMUstate, or deserialized, is used only when it could be one of
 * this instance's: a single known mode, a finite time, parameters that validate and a discrete
 * state whose indices stay within their arrays (a corrupted state indexed out of bounds).
 * NULL when usable, else the reason. */
static inline bool boolByte(const bool *b) { /* its byte read as a byte: defined for any */
    return *(const unsigned char *)b <= 1;
}

static inline const char *stateProblem(const ModelInstance *comp, const SimState *s) {
    unsigned mode;
    memcpy(&mode, &s->state, sizeof mode);
    if (mode == 0 || (mode & (mode - 1)) != 0 || mode > FatalState) return "an unknown mode";
    /* a mode only the other interface has: a model-exchange state in a co-simulation instance
     * (co-simulation here has no event mode) or a co-simulation one in a model-exchange
     * instance; set, it left the instance in a mode it never leaves */
    unsigned other = comp->type == ModelExchange
                         ? (unsigned)(StepComplete | StepInProgress | StepFailed | StepCanceled)
                         : (unsigned)(EventMode | ContinuousTimeMode);
    if (mode & other) return "a mode of the other interface (model exchange / co-simulation)";
    if (!(s->time == s->time) || s->time - s->time != 0.0) return "a time that is not finite";
    if (!boolByte(&s->newDiscreteStatesNeeded) || !boolByte(&s->terminateSimulation)
        || !boolByte(&s->valuesChanged) || !boolByte(&s->nextEventTimeDefined))
        return "a flag that is neither true nor false";
    ModelInstance *view = (ModelInstance *)malloc(sizeof *view);
    if (!view) return "no memory to check it";
    *view = *comp;
    view->s = *s;
    view->log = NULL;
    /* before initialization the parameters may be set in any order, an invalid combination
     * on the way included: they are checked when the instance leaves Initialization Mode */
    bool initialized = !(mode & (StartAndEnd | Instantiated | InitializationMode));
    const char *problem = initialized && validateParameters(view) != OK
                              ? "parameters out of range" : discreteStateProblem(view);
    free(view);
    return problem;
}

/* Deserialization's end: the state's bytes (after the header) checked (stateProblem) and
 * copied into `into` when it is not NULL, else into a new state; returns it, or NULL after
 * logging why (`function` names the FMI call). */
static inline SimState *checkedStateCopy(ModelInstance *comp, const char *function,
                                         const void *bytes, SimState *into) {
    SimState *state = (SimState *)malloc(sizeof(SimState)); /* large: not on the stack */
    if (!state) return NULL;
    memcpy(state, bytes, sizeof(SimState));
    const char *problem = stateProblem(comp, state);
    if (problem) {
        logError(comp, "%s: not a state of this FMU (%s)", function, problem);
        free(state);
        return NULL;
    }
    if (!into) return state;
    *into = *state;
    free(state);
    return into;
}

/* A co-simulation step that would end past the experiment's defined stop time: FMI has the FMU
 * return an error (as the Reference FMUs do), with the step's sum rounded as in a master's
 * t += h.  true when it is refused (logged). */
static inline bool pastStopTime(ModelInstance *comp, const char *function, double t, double h) {
    /* past by more than half the step: one step too many, not a master's accumulated rounding
     * (a time summed as t += h over 7.2e7 steps of 50 us ends 5e-6 s past 3600 s) */
    double tol = 1e-9 * (fabs(comp->stopTime) > 1.0 ? fabs(comp->stopTime) : 1.0);
    if (0.5 * h > tol) tol = 0.5 * h;
    if (!(t + h > comp->stopTime + tol)) return false;
    logError(comp, "%s: a step of %.17g s from t = %.17g s ends past the stop time %.17g s "
             "defined for the experiment; step refused", function, h, t, comp->stopTime);
    return true;
}

/* A set of several values is all or nothing: the state before it, restored when one value is
 * refused (NULL for a single value, which is refused before it is written). */
static inline SimState *stateBeforeSet(const ModelInstance *comp, size_t n) {
    if (n < 2) return NULL;
    SimState *saved = (SimState *)malloc(sizeof *saved);
    if (saved) *saved = comp->s;
    return saved;
}

static inline void endSet(ModelInstance *comp, SimState *saved, bool refused) {
    if (!saved) return;
    if (refused) comp->s = *saved;
    free(saved);
}

#endif
