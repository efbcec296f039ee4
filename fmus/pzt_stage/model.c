/* PZT nano-positioning stage: a bank of second-order plants with a seeded random redraw,
 * seeded Gaussian sensor noise, amplifier saturation, Bouc-Wen hysteresis and gain drift.
 *
 * Semantics are those of cosim/plant_sim.py (its module docstring is the reference):
 * observer canonical form dx1 = -a1 x1 + x2 + b1 u, dx2 = -a0 x1 + b0 u, y_true = x1; at a
 * redraw either y and dy/dt are kept (redraw_state = 1, physical: x2' = x2 + (a1' - a1) x1 +
 * (b1 - b1') u) or (x1, x2) (redraw_state = 0, canonical); co-simulation steps exact by
 * zero-order hold (expm of the augmented matrix,
 * cached per plant for the step size), split at redraw times; counter-based splitmix64 random
 * numbers (cosim/plant_random.py) for the redraw and for Box-Muller noise.
 */
#include <math.h>
#include <string.h>

#include "model.h"

/* ---- counter-based random numbers (identical to cosim/plant_random.py) ---- */

#define GOLDEN_GAMMA 0x9E3779B97F4A7C15ULL
#define STREAM_GAMMA 0xD1B54A32D192ED03ULL
#define STREAM_REDRAW 1ULL
#define STREAM_NOISE 2ULL

static uint64_t mix64(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static uint64_t streamKey(int32_t seed, uint64_t stream) {
    return mix64((uint64_t)seed + stream * STREAM_GAMMA);
}

static uint64_t randomU64(uint64_t key, uint64_t counter) {
    return mix64(key + (counter + 1) * GOLDEN_GAMMA);
}

static double uniformOpen0(uint64_t key, uint64_t counter) {
    return (double)((randomU64(key, counter) >> 11) + 1) * (1.0 / 9007199254740992.0);
}

static double standardNormal(uint64_t key, uint64_t k) {
    const double two_pi = 2.0 * 3.141592653589793;
    double u1 = uniformOpen0(key, 2 * k);
    double u2 = uniformOpen0(key, 2 * k + 1);
    return sqrt(-2.0 * log(u1)) * cos(two_pi * u2);
}

static int32_t redrawIndex(uint64_t key, uint64_t interval, int32_t n_plants) {
    return (int32_t)(1 + randomU64(key, interval) % (uint64_t)n_plants);
}

/* the redraw interval of t: negative before t = 0 (a negative start time), the interval's key
 * then its two's complement (a defined conversion, where a negative double cast to an unsigned
 * type is not).  Interval j is [j period, (j + 1) period) with the boundaries as computed (the
 * doubles the step walks over and ME schedules), less the tolerance: from ~2^23 intervals on the
 * quotient's rounding exceeds SWITCH_TIME_TOL, and t / period at a boundary (j + 1) period could
 * floor to j (t = 32768.005 s, period 1 ms): the step's walk stayed on that boundary for ever and
 * ME scheduled its next time event at the current time. */
static int64_t switchInterval(double t, double period) {
    double q = floor(t / period + SWITCH_TIME_TOL);
    if (!(fabs(q) < 9.0e18)) q = q > 0.0 ? 9.0e18 : -9.0e18; /* a defined cast (ME time set far) */
    int64_t j = (int64_t)q;
    double tol = SWITCH_TIME_TOL * period;
    if (t >= (double)(j + 1) * period - tol) j++;
    else if (t < (double)j * period - tol) j--;
    return j;
}

/* ---- exact zero-order hold ---- */

static void matmul3(const double a[9], const double b[9], double out[9]) {
    double r[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            r[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
    memcpy(out, r, sizeof r);
}

/* expm of a 3x3 matrix by scaling and squaring with a degree-20 Taylor polynomial. */
static void expm3(const double m[9], double out[9]) {
    double norm = 0.0;
    for (int j = 0; j < 3; j++) {
        double col = fabs(m[j]) + fabs(m[3 + j]) + fabs(m[6 + j]);
        if (col > norm) norm = col;
    }
    int squarings = 0;
    if (norm > 0.25) squarings = (int)ceil(log2(norm / 0.25));
    double scale = ldexp(1.0, -squarings);
    double a[9], term[9], sum[9];
    for (int i = 0; i < 9; i++) {
        a[i] = m[i] * scale;
        term[i] = (i % 4 == 0) ? 1.0 : 0.0;
        sum[i] = term[i];
    }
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

static void zohMatrices(const double p[4], double h, double phi[4], double gamma[2]) {
    double m[9] = {-p[2] * h, h, p[0] * h, -p[3] * h, 0.0, p[1] * h, 0.0, 0.0, 0.0};
    double e[9];
    expm3(m, e);
    phi[0] = e[0]; phi[1] = e[1]; phi[2] = e[3]; phi[3] = e[4];
    gamma[0] = e[2]; gamma[1] = e[5];
}

/* Carry x2 over from plant `from` to plant `to` (1-based) under the input u in effect from the
 * redraw on: physical keeps dy/dt = -a1 x1 + x2 + b1 u, canonical keeps x2. */
static double carryOver(const ModelData *d, int32_t from, int32_t to, double x1, double x2,
                        double u) {
    if (from == to || d->redraw_state == 0) return x2;
    const double *o = d->plants[from - 1], *n = d->plants[to - 1];
    return x2 + (n[2] - o[2]) * x1 + (o[0] - n[0]) * u;
}

static void advance(ModelData *d, int32_t index, double h, bool cache, double u,
                    double *x1, double *x2) {
    double phi_local[4], gamma_local[2];
    const double *phi = phi_local, *gamma = gamma_local;
    int i = index - 1;
    if (cache) {
        if (d->cache_h[i] != h) {
            zohMatrices(d->plants[i], h, d->cache_phi[i], d->cache_gamma[i]);
            d->cache_h[i] = h;
        }
        phi = d->cache_phi[i];
        gamma = d->cache_gamma[i];
    } else {
        zohMatrices(d->plants[i], h, phi_local, gamma_local);
    }
    double n1 = phi[0] * *x1 + phi[1] * *x2 + gamma[0] * u;
    double n2 = phi[2] * *x1 + phi[3] * *x2 + gamma[1] * u;
    *x1 = n1;
    *x2 = n2;
}

/* ---- hysteresis, saturation, outputs ---- */

static double boucWenJump(const ModelData *d, double h, double v_from, double v_to) {
    int n = d->bw_substeps;
    double dv = (v_to - v_from) / n;
    double sign = dv > 0.0 ? 1.0 : -1.0;
    double alpha = d->bw_alpha, beta_s = d->bw_beta * sign, gamma = d->bw_gamma;
    for (int i = 0; i < n; i++) {
        double k1 = alpha - beta_s * h - gamma * fabs(h);
        double h2 = h + 0.5 * dv * k1;
        double k2 = alpha - beta_s * h2 - gamma * fabs(h2);
        double h3 = h + 0.5 * dv * k2;
        double k3 = alpha - beta_s * h3 - gamma * fabs(h3);
        double h4 = h + dv * k3;
        double k4 = alpha - beta_s * h4 - gamma * fabs(h4);
        h = h + dv * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0;
    }
    return h;
}

static bool hysteresisOn(const ModelData *d) {
    return d->bw_alpha != 0.0 || d->bw_beta != 0.0 || d->bw_gamma != 0.0;
}

static double saturate(const ModelData *d, double v) {
    double s = v > d->v_min ? v : d->v_min;
    return s < d->v_max ? s : d->v_max;
}

static int32_t indexAt(const ModelData *d, double t) {
    if (d->switch_period > 0.0)
        return redrawIndex(d->redraw_key, (uint64_t)switchInterval(t, d->switch_period),
                           d->n_plants);
    return d->active_index;
}

static void updateOutputs(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    d->y = d->x1;
    if (d->noise_std != 0.0)
        d->y = d->x1 + d->noise_std * standardNormal(d->noise_key, d->noise_counter);
}

/* ---- model interface ---- */

void setStartValues(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    static const double defaults[N_PLANTS][4] = DEFAULT_PLANTS;
    memset(d, 0, sizeof *d);
    memcpy(d->plants, defaults, sizeof defaults);
    d->n_plants = DEFAULT_N_PLANTS;
    d->active_index = DEFAULT_ACTIVE_INDEX;
    d->switch_period = DEFAULT_SWITCH_PERIOD;
    d->switch_seed = DEFAULT_SWITCH_SEED;
    d->noise_std = DEFAULT_NOISE_STD;
    d->noise_seed = DEFAULT_NOISE_SEED;
    d->v_min = DEFAULT_V_MIN;
    d->v_max = DEFAULT_V_MAX;
    d->bw_alpha = DEFAULT_BW_ALPHA;
    d->bw_beta = DEFAULT_BW_BETA;
    d->bw_gamma = DEFAULT_BW_GAMMA;
    d->gain_drift = DEFAULT_GAIN_DRIFT;
    d->bw_substeps = DEFAULT_BW_SUBSTEPS;
    d->redraw_state = DEFAULT_REDRAW_STATE;
    d->plant_index = d->active_index;
    d->state_index = d->active_index;
}

Status validateParameters(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    if (d->n_plants < 1 || d->n_plants > N_PLANTS) {
        logError(comp, "n_plants = %d is out of range: expected 1..%d", (int)d->n_plants, N_PLANTS);
        return Error;
    }
    if (!(isfinite(d->switch_period) && d->switch_period >= 0.0)) {
        logError(comp, "switch_period = %g: expected a finite number >= 0", d->switch_period);
        return Error;
    }
    if (d->switch_period > 0.0 && d->switch_period < MIN_SWITCH_PERIOD) {
        logError(comp, "switch_period = %g s: expected 0 (no redraw) or a period >= %g s (each "
                 "redraw is a time event in model exchange)", d->switch_period, MIN_SWITCH_PERIOD);
        return Error;
    }
    /* the active plant is active_index only without redraws (switch_period = 0) */
    if (d->switch_period == 0.0 && (d->active_index < 1 || d->active_index > d->n_plants)) {
        logError(comp, "active_index = %d is out of range: expected 1..%d", (int)d->active_index,
                 (int)d->n_plants);
        return Error;
    }
    if (!(isfinite(d->noise_std) && d->noise_std >= 0.0)) {
        logError(comp, "noise_std = %g: expected a finite number >= 0", d->noise_std);
        return Error;
    }
    if (d->noise_std > MAX_NOISE_STD) {
        logError(comp, "noise_std = %g um: expected at most %g um (a sensor noise std in um, not "
                 "pm or nm)", d->noise_std, MAX_NOISE_STD);
        return Error;
    }
    if (d->redraw_state != 0 && d->redraw_state != 1) {
        logError(comp, "redraw_state = %d: expected 1 (physical) or 0 (canonical)",
                 (int)d->redraw_state);
        return Error;
    }
    if (d->switch_seed < 0 || d->noise_seed < 0) {
        logError(comp, "switch_seed = %d, noise_seed = %d: expected seeds >= 0",
                 (int)d->switch_seed, (int)d->noise_seed);
        return Error;
    }
    if (isnan(d->v_min) || isnan(d->v_max) || d->v_min > d->v_max) {
        logError(comp, "saturation v_min = %g > v_max = %g: expected v_min <= v_max", d->v_min,
                 d->v_max);
        return Error;
    }
    if (!isfinite(d->bw_alpha) || !isfinite(d->bw_beta) || !isfinite(d->bw_gamma) ||
        !isfinite(d->gain_drift)) {
        logError(comp, "hysteresis or gain drift parameters not finite");
        return Error;
    }
    /* each step with a change of v runs bw_substeps RK4 sub-steps: unbounded, 2^31 - 1 of them
     * took tens of seconds a step */
    if (d->bw_substeps < 1 || d->bw_substeps > MAX_BW_SUBSTEPS) {
        logError(comp, "bw_substeps = %d is out of range: expected 1..%d", (int)d->bw_substeps,
                 MAX_BW_SUBSTEPS);
        return Error;
    }
    for (int i = 0; i < d->n_plants; i++) {
        const double *p = d->plants[i];
        if (!(isfinite(p[0]) && isfinite(p[1]) && p[2] > 0.0 && p[3] > 0.0 && isfinite(p[2]) &&
              isfinite(p[3]))) {
            logError(comp, "plant G%d: expected finite b1, b0 and a1 > 0, a0 > 0 (stable)", i + 1);
            return Error;
        }
    }
    return OK;
}

Status initializeModel(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    d->redraw_key = streamKey(d->switch_seed, STREAM_REDRAW);
    d->noise_key = streamKey(d->noise_seed, STREAM_NOISE);
    for (int i = 0; i < N_PLANTS; i++) d->cache_h[i] = 0.0;
    /* x1 (y_true) and x2 keep their start values: 0, or what was set before this call */
    d->h = 0.0;
    d->v_applied = 0.0;
    d->noise_counter = 0;
    d->plant_index = indexAt(d, comp->s.time);
    d->state_index = d->plant_index;
    comp->s.nextEventTimeDefined = d->switch_period > 0.0;
    if (comp->s.nextEventTimeDefined)
        comp->s.nextEventTime =
            (double)(switchInterval(comp->s.time, d->switch_period) + 1) * d->switch_period;
    updateOutputs(comp);
    return OK;
}

bool isInput(ValueReference vr) { return vr == vr_v; }

static double *float64Parameter(ModelData *d, ValueReference vr) {
    switch (vr) {
        case vr_switch_period: return &d->switch_period;
        case vr_noise_std: return &d->noise_std;
        case vr_v_min: return &d->v_min;
        case vr_v_max: return &d->v_max;
        case vr_bw_alpha: return &d->bw_alpha;
        case vr_bw_beta: return &d->bw_beta;
        case vr_bw_gamma: return &d->bw_gamma;
        case vr_gain_drift: return &d->gain_drift;
        default: break;
    }
    if (vr >= vr_plant_base && vr < vr_plant_base + 4 * N_PLANTS)
        return &d->plants[(vr - vr_plant_base) / 4][(vr - vr_plant_base) % 4];
    return NULL;
}

static void derivatives(const ModelInstance *comp, double dx[]);

Status getFloat64(ModelInstance *comp, ValueReference vr, double *value) {
    ModelData *d = &comp->s.data;
    double dx[NX];
    switch (vr) {
        case vr_time: *value = comp->s.time; return OK;
        case vr_v: *value = d->v; return OK;
        case vr_y: updateOutputs(comp); *value = d->y; return OK;
        case vr_y_true: *value = d->x1; return OK;
        case vr_x2: *value = d->x2; return OK;
        case vr_der_y_true: derivatives(comp, dx); *value = dx[0]; return OK;
        case vr_der_x2: derivatives(comp, dx); *value = dx[1]; return OK;
        case vr_hysteresis: *value = d->h; return OK;
        default: break;
    }
    double *p = float64Parameter(d, vr);
    if (!p) {
        logError(comp, "unknown Real value reference %u", (unsigned)vr);
        return Error;
    }
    *value = *p;
    return OK;
}

Status setFloat64(ModelInstance *comp, ValueReference vr, double value) {
    ModelData *d = &comp->s.data;
    if (vr == vr_v) {
        if (!isfinite(value)) {
            logError(comp, "input v = %g refused: expected a finite voltage", value);
            return Error;
        }
        d->v = value;
        return OK;
    }
    if (vr == vr_y_true || vr == vr_x2) { /* the states' start values (before initialization) */
        if (!isfinite(value)) {
            logError(comp, "start value of %s = %g refused: expected a finite number",
                     vr == vr_y_true ? "y_true" : "x2", value);
            return Error;
        }
        if (vr == vr_y_true) d->x1 = value;
        else d->x2 = value;
        return OK;
    }
    double *p = float64Parameter(d, vr);
    if (!p) {
        logError(comp, "Real value reference %u cannot be set", (unsigned)vr);
        return Error;
    }
    if (isnan(value) || (isinf(value) && vr != vr_v_min && vr != vr_v_max)) {
        logError(comp, "parameter (value reference %u) = %g refused: expected a finite number",
                 (unsigned)vr, value);
        return Error;
    }
    *p = value;
    return OK;
}

static int32_t *int32Parameter(ModelData *d, ValueReference vr) {
    switch (vr) {
        case vr_active_index: return &d->active_index;
        case vr_switch_seed: return &d->switch_seed;
        case vr_noise_seed: return &d->noise_seed;
        case vr_bw_substeps: return &d->bw_substeps;
        case vr_n_plants: return &d->n_plants;
        case vr_redraw_state: return &d->redraw_state;
        default: return NULL;
    }
}

Status getInt32(ModelInstance *comp, ValueReference vr, int32_t *value) {
    ModelData *d = &comp->s.data;
    if (vr == vr_plant_index) {
        *value = d->plant_index;
        return OK;
    }
    int32_t *p = int32Parameter(d, vr);
    if (!p) {
        logError(comp, "unknown Integer value reference %u", (unsigned)vr);
        return Error;
    }
    *value = *p;
    return OK;
}

Status setInt32(ModelInstance *comp, ValueReference vr, int32_t value) {
    int32_t *p = int32Parameter(&comp->s.data, vr);
    if (!p) {
        logError(comp, "Integer value reference %u cannot be set", (unsigned)vr);
        return Error;
    }
    *p = value;
    return OK;
}

void getContinuousStates(ModelInstance *comp, double x[], size_t nx) {
    (void)nx;
    x[0] = comp->s.data.x1;
    x[1] = comp->s.data.x2;
}

Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx) {
    (void)nx;
    if (!isfinite(x[0]) || !isfinite(x[1])) {
        logError(comp, "continuous states (%g, %g) refused: not finite", x[0], x[1]);
        return Error;
    }
    comp->s.data.x1 = x[0];
    comp->s.data.x2 = x[1];
    return OK;
}

/* The held input after saturation, and in *h_out the Bouc-Wen state carried to it (d is not
 * changed). */
static double plantInput(const ModelData *d, double *h_out) {
    double v_sat = saturate(d, d->v);
    double h = d->h;
    if (hysteresisOn(d) && v_sat != d->v_applied) h = boucWenJump(d, h, d->v_applied, v_sat);
    *h_out = h;
    return v_sat;
}

/* The derivatives at the instance's state and input, with h carried to v (nothing changed:
 * what a get of der(y_true) or der(x2) returns). */
static void derivatives(const ModelInstance *comp, double dx[]) {
    const ModelData *d = &comp->s.data;
    double h;
    double u = plantInput(d, &h) - h;
    if (d->gain_drift != 0.0) u *= 1.0 + d->gain_drift * comp->s.time;
    const double *p = d->plants[d->plant_index - 1];
    dx[0] = -p[2] * d->x1 + d->x2 + p[0] * u;
    dx[1] = -p[3] * d->x1 + p[1] * u;
}

void getDerivatives(ModelInstance *comp, double dx[], size_t nx) {
    (void)nx;
    ModelData *d = &comp->s.data;
    derivatives(comp, dx);
    /* ME: h follows v when the derivatives are first evaluated after v changed */
    double h;
    d->v_applied = plantInput(d, &h);
    d->h = h;
}

void getNominals(ModelInstance *comp, double nominals[], size_t nx) {
    (void)comp;
    (void)nx;
    nominals[0] = 1.0;
    nominals[1] = 1.0;
}

void eventUpdate(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    comp->s.newDiscreteStatesNeeded = false;
    comp->s.terminateSimulation = false;
    comp->s.valuesChanged = false;
    if (d->switch_period > 0.0) {
        int32_t index = indexAt(d, comp->s.time);
        if (index != d->plant_index) {
            logEvent(comp, "t = %.9g s: plant redraw %d -> %d", comp->s.time, (int)d->plant_index,
                     (int)index);
            if (d->redraw_state == 1) {
                double h;
                double u = plantInput(d, &h) - h;
                if (d->gain_drift != 0.0) u *= 1.0 + d->gain_drift * comp->s.time;
                d->x2 = carryOver(d, d->state_index, index, d->x1, d->x2, u);
            }
            d->plant_index = index;
            d->state_index = index;
            comp->s.valuesChanged = true;
        }
        comp->s.nextEventTimeDefined = true;
        comp->s.nextEventTime =
            (double)(switchInterval(comp->s.time, d->switch_period) + 1) * d->switch_period;
    }
}

const char *discreteStateProblem(const ModelInstance *comp) {
    const ModelData *d = &comp->s.data;
    if (comp->s.state & (StartAndEnd | Instantiated | InitializationMode))
        return NULL; /* initializeModel sets the discrete state anew on leaving these */
    if (d->plant_index < 1 || d->plant_index > d->n_plants || d->state_index < 1
        || d->state_index > d->n_plants)
        return "a plant index out of range";
    if (!isfinite(d->x1) || !isfinite(d->x2) || !isfinite(d->h) || !isfinite(d->v_applied))
        return "a state that is not finite";
    return NULL;
}

void completedIntegratorStep(ModelInstance *comp) {
    comp->s.data.noise_counter++; /* ME: the noise sample advances per integrator step */
}

Status doStep(ModelInstance *comp, double dt) {
    ModelData *d = &comp->s.data;
    if (!(isfinite(dt) && dt > 0.0)) {
        logError(comp, "communication step size %g refused: expected a finite step > 0", dt);
        return Error;
    }
    if (!isfinite(d->v)) {
        logError(comp, "input v = %g refused: expected a finite voltage", d->v);
        return Error;
    }
    double h;
    double v_sat = plantInput(d, &h);
    double u = v_sat - h;
    double t0 = comp->s.time;
    if (d->gain_drift != 0.0) u *= 1.0 + d->gain_drift * t0;
    double t_end = t0 + dt;
    if (!isfinite(t_end)) {
        logError(comp, "communication step size %g refused: the end time is not finite", dt);
        return Error;
    }
    if (d->switch_period > 0.0 && dt > MAX_REDRAWS_PER_STEP * d->switch_period) {
        logError(comp, "communication step size %g refused: it spans more than %g plant redraw "
                 "periods of %g s; use shorter steps", dt, MAX_REDRAWS_PER_STEP, d->switch_period);
        return Error;
    }
    if (d->switch_period > 0.0 && !(fabs(t0) / d->switch_period < MAX_REDRAW_INTERVAL
                                    && fabs(t_end) / d->switch_period < MAX_REDRAW_INTERVAL)) {
        logError(comp, "step from t = %g s refused: the time is beyond 2^52 plant redraw periods "
                 "of %g s from 0, where the redraw schedule cannot be resolved", t0,
                 d->switch_period);
        return Error;
    }
    double x1 = d->x1, x2 = d->x2;
    double piece = dt;
    bool cache = true;
    int32_t index = d->active_index;
    int32_t state_index = d->state_index;
    if (d->switch_period > 0.0) {
        double period = d->switch_period;
        int64_t j;
        for (;;) {
            j = switchInterval(t0, period);
            double boundary = (double)(j + 1) * period;
            if (t_end <= boundary + SWITCH_TIME_TOL * period) break;
            int32_t piece_index = redrawIndex(d->redraw_key, (uint64_t)j, d->n_plants);
            x2 = carryOver(d, state_index, piece_index, x1, x2, u);
            state_index = piece_index;
            advance(d, piece_index, boundary - t0, false, u, &x1, &x2);
            t0 = boundary;
            piece = t_end - t0;
            cache = false;
        }
        index = redrawIndex(d->redraw_key, (uint64_t)j, d->n_plants);
    }
    x2 = carryOver(d, state_index, index, x1, x2, u);
    advance(d, index, piece, cache, u, &x1, &x2);
    if (!isfinite(x1) || !isfinite(x2) || !isfinite(h)) {
        logError(comp, "v = %g over a step of %g s drives the state to a non-finite value; "
                 "step refused (set saturation limits, or take a shorter step)", d->v, dt);
        return Error;
    }
    d->x1 = x1;
    d->x2 = x2;
    d->h = h;
    d->v_applied = v_sat;
    d->state_index = index;
    comp->s.time = t_end;
    d->noise_counter++;
    int32_t new_index = indexAt(d, t_end);
    if (new_index != d->plant_index)
        logEvent(comp, "t = %.9g s: plant redraw %d -> %d", t_end, (int)d->plant_index,
                 (int)new_index);
    d->plant_index = new_index;
    updateOutputs(comp);
    return OK;
}
