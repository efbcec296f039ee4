/* Switching-controller model: the PI bank and the receding-horizon selector of
 * cosim.supervisor, written against the FMI-neutral model interface (model.h).
 *
 * One communication step [t_k, t_k + T] computes sample k: it reads the inputs y(k) (and r(k)
 * when the reference is an input), decides (every sample or at slot boundaries), applies the
 * chosen PI and publishes v(k) as the output at t_k + T.  A master that hands values over after
 * all FMUs have stepped (libcosim) therefore applies v(k) over [t_{k+1}, t_{k+2}]: the
 * toolchain's "delayed" coupling.
 *
 * Prediction (as in cosim.supervisor): the plant model is the ZOH difference equation
 * y(k+1) = -a1d y(k) - a2d y(k-1) + b1d v(k) + b2d v(k-1) started from the measured
 * [y(k), y(k-1), v(k-1)], the controller from the bank's own state; every one of the M^SP
 * sequences (lexicographic, slot 0 most significant) is simulated over HP samples and costs the
 * sum of (r(k+j) - y(k+j))^2, j = 1..HP.  The least cost wins, the lowest index on a tie, and a
 * change of controller needs the best cost to beat the best one that keeps the active controller
 * by (1 - h)^2 (1 - TIE_REL) less TIE_ABS_UM2 per sample.
 */
#include <math.h>
#include <string.h>

#include "model.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* ---- ZOH discretisation of the plant model ---- */

static void matmul3(const double a[9], const double b[9], double out[9]) {
    double t[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            t[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
    memcpy(out, t, sizeof t);
}

/* exp(m) by scaling and squaring with a 20-term Taylor series (norm scaled below 0.5) */
static void expm3(const double m[9], double out[9]) {
    double norm = 0.0;
    for (int i = 0; i < 3; i++) {
        double row = fabs(m[3 * i]) + fabs(m[3 * i + 1]) + fabs(m[3 * i + 2]);
        if (row > norm) norm = row;
    }
    int squarings = 0;
    while (norm > 0.5 && squarings < 60) {
        norm *= 0.5;
        squarings++;
    }
    double a[9], term[9], sum[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    double scale = ldexp(1.0, -squarings);
    for (int i = 0; i < 9; i++) a[i] = m[i] * scale;
    memcpy(term, sum, sizeof term);
    for (int k = 1; k <= 20; k++) {
        matmul3(term, a, term);
        for (int i = 0; i < 9; i++) {
            term[i] /= k;
            sum[i] += term[i];
        }
    }
    for (int s = 0; s < squarings; s++) matmul3(sum, sum, sum);
    memcpy(out, sum, sizeof sum);
}

/* (a1d, a2d, b1d, b2d) of b1 s + b0 over s^2 + a1 s + a0, as cosim.supervisor.discrete_arx */
static void discreteArx(const double g[4], double h, double arx[4]) {
    double m[9] = {-g[2] * h, h, g[0] * h, -g[3] * h, 0.0, g[1] * h, 0.0, 0.0, 0.0};
    double e[9];
    expm3(m, e);
    double p00 = e[0], p01 = e[1], p10 = e[3], p11 = e[4], g0 = e[2], g1 = e[5];
    arx[0] = -(p00 + p11);
    arx[1] = p00 * p11 - p01 * p10;
    arx[2] = g0;
    arx[3] = p01 * g1 - p11 * g0;
}

static void polesZeroGain(ModelData *d) {
    const double *g = d->nominal;
    double disc = g[2] * g[2] - 4.0 * g[3];
    double root = disc >= 0.0 ? sqrt(disc) : NAN;
    d->p1 = (-g[2] - root) / 2.0;
    d->p2 = (-g[2] + root) / 2.0;
    d->z = -g[1] / g[0];
    d->k = g[0];
}

/* ---- the reference, as cosim.signals ---- */

static double pyMod(double x, double period) {
    double m = fmod(x, period);
    if (m != 0.0 && ((m < 0.0) != (period < 0.0))) m += period;
    return m;
}

static double referenceAt(const ModelData *d, int64_t sample) {
    const double *p = d->ref;
    double t = (double)sample * d->sample_time;
    switch (d->ref_kind) {
        case REF_SQUARE: {
            double phase = pyMod(t - p[REF_SQUARE_FIRST_RISE] + 1e-9, p[REF_SQUARE_PERIOD]);
            int high = (t + 1e-9 >= p[REF_SQUARE_FIRST_RISE]) &&
                       (phase < p[REF_SQUARE_PERIOD] / 2.0);
            return high ? p[REF_SQUARE_HIGH] : p[REF_SQUARE_LOW];
        }
        case REF_STEP:
            return t + 1e-9 >= p[REF_STEP_TIME] ? p[REF_STEP_FINAL] : p[REF_STEP_INITIAL];
        case REF_RAMP: {
            double dt = t - p[REF_RAMP_START];
            double r = p[REF_RAMP_INITIAL] + p[REF_RAMP_SLOPE] * (dt > 0.0 ? dt : 0.0);
            if (isinf(p[REF_RAMP_FINAL])) return r; /* a ramp that does not stop */
            if (p[REF_RAMP_SLOPE] >= 0.0) return r < p[REF_RAMP_FINAL] ? r : p[REF_RAMP_FINAL];
            return r > p[REF_RAMP_FINAL] ? r : p[REF_RAMP_FINAL];
        }
        case REF_SINE: {
            double angle = 2.0 * M_PI * p[REF_SINE_FREQUENCY] * t +
                           p[REF_SINE_PHASE_DEG] * (M_PI / 180.0);
            return p[REF_SINE_OFFSET] + p[REF_SINE_AMPLITUDE] * sin(angle);
        }
        default:
            return d->r; /* an input: held over the horizon */
    }
}

/* ---- the PI bank, as cosim.controllers.PIBank ---- */

static double bankStep(ModelData *d, int index, double e) {
    double kp = d->kp[index], ki_t = d->ki[index] * d->sample_time;
    if (d->integrator == INTEGRATOR_SHARED) {
        double v = kp * e + d->integral;
        d->integral += ki_t * e;
        return v;
    }
    double v = d->bank_v_prev + kp * (e - d->bank_e_prev) + ki_t * d->bank_e_prev;
    d->bank_v_prev = v;
    d->bank_e_prev = e;
    return v;
}

/* ---- the selector, as cosim.supervisor.Supervisor ---- */

/* predicted cost (sum of squared errors, um^2) of the sequence with lexicographic index s */
static double sequenceCost(const ModelData *d, int32_t s, const double r[]) {
    int32_t digits[MAX_SLOTS];
    for (int l = d->slots - 1; l >= 0; l--) {
        digits[l] = s % N_CONTROLLERS;
        s /= N_CONTROLLERS;
    }
    const double a1d = d->arx[0], a2d = d->arx[1], b1d = d->arx[2], b2d = d->arx[3];
    double y = d->y, y1 = d->y_prev, v1 = d->v_prev;
    double x0, x1 = 0.0; /* controller state: [I] or [v(k-1), e(k-1)] */
    if (d->integrator == INTEGRATOR_SHARED) {
        x0 = d->integral;
    } else {
        x0 = d->bank_v_prev;
        x1 = d->bank_e_prev;
    }
    double cost = 0.0;
    int j = 0;
    for (int l = 0; l < d->slots; l++) {
        int i = digits[l];
        double kp = d->kp[i], ki_t = d->ki[i] * d->sample_time;
        for (int n = 0; n < d->slot_length[l]; n++, j++) {
            double e = r[j] - y, v;
            if (d->integrator == INTEGRATOR_SHARED) {
                v = x0 + kp * e;
                x0 = x0 + ki_t * e;
            } else {
                v = x0 + (ki_t - kp) * x1 + kp * e;
                x0 = v;
                x1 = e;
            }
            double y_next = -a1d * y - a2d * y1 + b1d * v + b2d * v1;
            y1 = y;
            y = y_next;
            v1 = v;
            double err = r[j + 1] - y;
            cost += err * err;
        }
    }
    return cost;
}

static void decide(ModelData *d, const double r[]) {
    double best_cost = INFINITY, stay_cost = INFINITY;
    int32_t best = 0;
    int32_t per_first = d->sequences / N_CONTROLLERS;
    for (int32_t s = 0; s < d->sequences; s++) {
        double cost = sequenceCost(d, s, r);
        if (cost < best_cost) {
            best_cost = cost;
            best = s;
        }
        if (s / per_first == d->active && cost < stay_cost) stay_cost = cost;
    }
    int32_t choice = best / per_first;
    if (choice != d->active &&
        best_cost >= d->keep_factor * stay_cost - TIE_ABS_UM2 * d->horizon)
        choice = d->active;
    d->active = choice;
    d->hold_left = d->decision == DECIDE_EVERY_SAMPLE ? 1 : d->slot_length[0];
}

/* ---- model interface ---- */

void setStartValues(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    static const double kp[N_CONTROLLERS] = DEFAULT_KP, ki[N_CONTROLLERS] = DEFAULT_KI;
    static const double nominal[4] = DEFAULT_NOMINAL;
    memset(d, 0, sizeof *d);
    memcpy(d->kp, kp, sizeof kp);
    memcpy(d->ki, ki, sizeof ki);
    memcpy(d->nominal, nominal, sizeof nominal);
    d->sample_time = DEFAULT_SAMPLE_TIME;
    d->horizon = DEFAULT_HORIZON;
    d->slots = DEFAULT_SLOTS;
    static const double ref[N_REF_PARAMETERS] = DEFAULT_REF;
    d->decision = DEFAULT_DECISION;
    d->integrator = DEFAULT_INTEGRATOR;
    d->hysteresis = DEFAULT_HYSTERESIS;
    d->ref_kind = DEFAULT_REF_KIND;
    memcpy(d->ref, ref, sizeof ref);
    polesZeroGain(d);
}

static Status refuse(ModelInstance *comp, const char *what) {
    logError(comp, "%s", what);
    return Error;
}

Status validateParameters(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    for (int i = 0; i < N_CONTROLLERS; i++)
        if (!isfinite(d->kp[i]) || !isfinite(d->ki[i]))
            return refuse(comp, "kp_*, ki_*: expected finite gains");
    if (!(isfinite(d->sample_time) && d->sample_time > 0.0))
        return refuse(comp, "sample_time: expected a finite T > 0 (s)");
    if (d->slots < 1 || d->slots > MAX_SLOTS || d->horizon < d->slots || d->horizon > MAX_HORIZON) {
        logError(comp, "horizon_samples = %d, slots = %d: expected 1 <= slots <= %d and "
                 "slots <= horizon_samples <= %d", (int)d->horizon, (int)d->slots, MAX_SLOTS,
                 MAX_HORIZON);
        return Error;
    }
    if (d->decision != DECIDE_EVERY_SAMPLE && d->decision != DECIDE_SLOT_BOUNDARY)
        return refuse(comp, "decision: expected 0 (every_sample) or 1 (slot_boundary)");
    if (d->integrator != INTEGRATOR_SHARED && d->integrator != INTEGRATOR_VELOCITY)
        return refuse(comp, "integrator: expected 0 (shared) or 1 (velocity)");
    if (!(d->hysteresis >= 0.0 && d->hysteresis < 1.0))
        return refuse(comp, "switch_hysteresis: expected 0 <= h < 1");
    const double *g = d->nominal;
    if (!(isfinite(g[0]) && g[0] != 0.0 && isfinite(g[1]) && g[2] > 0.0 && g[3] > 0.0 &&
          isfinite(g[2]) && isfinite(g[3])))
        return refuse(comp, "G0.*: expected finite b1 != 0, b0 and a1 > 0, a0 > 0 (stable)");
    if (d->ref_kind < REF_INPUT || d->ref_kind > REF_SINE)
        return refuse(comp, "ref_kind: expected 0 input, 1 square, 2 step, 3 ramp or 4 sine");
    if (d->ref_kind == REF_SQUARE && !(d->ref[REF_SQUARE_PERIOD] > 0.0))
        return refuse(comp, "square_period: expected a period > 0 (s)");
    return OK;
}

Status initializeModel(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    discreteArx(d->nominal, d->sample_time, d->arx);
    polesZeroGain(d);
    double keep = 1.0 - d->hysteresis;
    d->keep_factor = keep * keep * (1.0 - TIE_REL);
    int32_t base = d->horizon / d->slots, extra = d->horizon % d->slots;
    for (int l = 0; l < d->slots; l++) d->slot_length[l] = base + (l < extra ? 1 : 0);
    d->sequences = 1;
    for (int l = 0; l < d->slots; l++) d->sequences *= N_CONTROLLERS;
    d->sample = 0;
    d->integral = d->bank_v_prev = d->bank_e_prev = 0.0;
    d->y_prev = d->v_prev = 0.0;
    d->active = 0;
    d->hold_left = 0;
    d->v = 0.0;
    d->controller = 0;
    d->r_used = 0.0;
    return OK;
}

bool isInput(ValueReference vr) { return vr == vr_r || vr == vr_y; }

static double *float64Variable(ModelData *d, ValueReference vr) {
    if (vr >= vr_kp_base && vr < vr_kp_base + N_CONTROLLERS) return &d->kp[vr - vr_kp_base];
    if (vr >= vr_ki_base && vr < vr_ki_base + N_CONTROLLERS) return &d->ki[vr - vr_ki_base];
    if (vr >= vr_nominal_base && vr < vr_nominal_base + 4) return &d->nominal[vr - vr_nominal_base];
    if (vr >= vr_ref_base && vr < vr_ref_base + N_REF_PARAMETERS) return &d->ref[vr - vr_ref_base];
    switch (vr) {
        case vr_r: return &d->r;
        case vr_y: return &d->y;
        case vr_sample_time: return &d->sample_time;
        case vr_hysteresis: return &d->hysteresis;
        default: return NULL;
    }
}

Status getFloat64(ModelInstance *comp, ValueReference vr, double *value) {
    ModelData *d = &comp->s.data;
    switch (vr) {
        case vr_v: *value = d->v; return OK;
        case vr_r_used: *value = d->r_used; return OK;
        case vr_p1: *value = d->p1; return OK;
        case vr_p2: *value = d->p2; return OK;
        case vr_z: *value = d->z; return OK;
        case vr_k: *value = d->k; return OK;
        default: break;
    }
    double *p = float64Variable(d, vr);
    if (!p) {
        logError(comp, "unknown Real value reference %u", (unsigned)vr);
        return Error;
    }
    *value = *p;
    return OK;
}

Status setFloat64(ModelInstance *comp, ValueReference vr, double value) {
    double *p = float64Variable(&comp->s.data, vr);
    if (!p) {
        logError(comp, "Real value reference %u cannot be set", (unsigned)vr);
        return Error;
    }
    bool may_be_infinite = vr == vr_ref_base + REF_RAMP_FINAL;
    if (isnan(value) || (isinf(value) && !may_be_infinite)) {
        logError(comp, "value reference %u = %g refused: expected a finite number",
                 (unsigned)vr, value);
        return Error;
    }
    *p = value;
    return OK;
}

static int32_t *int32Variable(ModelData *d, ValueReference vr) {
    switch (vr) {
        case vr_horizon: return &d->horizon;
        case vr_slots: return &d->slots;
        case vr_decision: return &d->decision;
        case vr_integrator: return &d->integrator;
        case vr_ref_kind: return &d->ref_kind;
        default: return NULL;
    }
}

Status getInt32(ModelInstance *comp, ValueReference vr, int32_t *value) {
    ModelData *d = &comp->s.data;
    if (vr == vr_controller) {
        *value = d->controller;
        return OK;
    }
    int32_t *p = int32Variable(d, vr);
    if (!p) {
        logError(comp, "unknown Integer value reference %u", (unsigned)vr);
        return Error;
    }
    *value = *p;
    return OK;
}

Status setInt32(ModelInstance *comp, ValueReference vr, int32_t value) {
    int32_t *p = int32Variable(&comp->s.data, vr);
    if (!p) {
        logError(comp, "Integer value reference %u cannot be set", (unsigned)vr);
        return Error;
    }
    *p = value;
    return OK;
}

/* no continuous states: the model-exchange hooks of model.h are empty */
void getContinuousStates(ModelInstance *comp, double x[], size_t nx) {
    (void)comp; (void)x; (void)nx;
}
Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx) {
    (void)comp; (void)x; (void)nx;
    return OK;
}
void getDerivatives(ModelInstance *comp, double dx[], size_t nx) {
    (void)comp; (void)dx; (void)nx;
}
void getNominals(ModelInstance *comp, double nominals[], size_t nx) {
    (void)comp; (void)nominals; (void)nx;
}
void eventUpdate(ModelInstance *comp) {
    comp->s.newDiscreteStatesNeeded = false;
    comp->s.terminateSimulation = false;
    comp->s.valuesChanged = false;
    comp->s.nextEventTimeDefined = false;
}
void completedIntegratorStep(ModelInstance *comp) { (void)comp; }

Status doStep(ModelInstance *comp, double dt) {
    ModelData *d = &comp->s.data;
    if (!(fabs(dt - d->sample_time) <= STEP_TOL * d->sample_time)) {
        logError(comp, "communication step size %.17g refused: expected the sample time T = %g s",
                 dt, d->sample_time);
        return Error;
    }
    if (!isfinite(d->y) || !isfinite(d->r)) {
        logError(comp, "inputs y = %g, r = %g refused: expected finite values", d->y, d->r);
        return Error;
    }
    double r[MAX_HORIZON + 1];
    for (int j = 0; j <= d->horizon; j++) r[j] = referenceAt(d, d->sample + j);
    if (d->hold_left <= 0) decide(d, r);
    d->hold_left -= 1;
    double v = bankStep(d, d->active, r[0] - d->y);
    d->y_prev = d->y;
    d->v_prev = v;
    d->v = v;
    d->controller = d->active;
    d->r_used = r[0];
    d->sample += 1;
    comp->s.time += dt;
    return OK;
}
