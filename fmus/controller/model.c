/* Switching-controller model: the PI bank and the receding-horizon selector of
 * cosim.loop.supervisor, written against the FMI-neutral model interface (model.h).
 *
 * One communication step [t_k, t_k + T] computes sample k: it reads the inputs y(k) (and r(k)
 * when the reference is an input), decides (every sample or at slot boundaries), applies the
 * chosen PI and publishes v(k) as the output at t_k + T.  A master that hands values over after
 * all FMUs have stepped (libcosim, fmpy's simulate_ssp) therefore applies v(k) over
 * [t_{k+1}, t_{k+2}]: the toolchain's "delayed" coupling.  With delay_compensation the step
 * instead computes sample k again from y(k) for the state, predicts y(k+1) and publishes v(k+1)
 * (compensatedStep, cosim.loop.compensation): such a master then gives the direct loop.
 *
 * Prediction (as in cosim.supervisor): the plant model is the ZOH difference equation
 * y(k+1) = -a1d y(k) - a2d y(k-1) + b1d v(k) + b2d v(k-1) started from the measured
 * [y(k), y(k-1), v(k-1)] (predictor = 0, level), or its incremental form, (1 - q^-1) times both
 * sides, from [y(k), y(k-1), y(k-2), v(k-1), v(k-2)] (predictor = 1); the controller from the
 * bank's own state; every one of the M^SP
 * sequences (lexicographic, slot 0 most significant) is simulated over HP samples and costs the
 * sum of (r(k+j) - y(k+j))^2, j = 1..HP.  The least cost wins, the lowest index on a tie, and a
 * change of controller needs the best cost to beat the best one that keeps the active controller
 * by (1 - h)^2 (1 - TIE_REL) less TIE_ABS_UM2 per sample.
 */
#include <complex.h>
#include <math.h>
#include <stdlib.h>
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

/* (a1d, a2d, b1d, b2d) of b1 s + b0 over s^2 + a1 s + a0, as cosim.supervisor.discrete_arx:
 * the closed form for distinct real nonzero poles, else the matrix exponential */
static void discreteArx(const double g[4], double h, double arx[4]) {
    double disc = g[2] * g[2] - 4.0 * g[3];
    double root = disc > 0.0 ? sqrt(disc) : 0.0;
    double q1 = (-g[2] - root) / 2.0, q2 = (-g[2] + root) / 2.0;
    if (disc > 0.0 && root > 1e-6 * fabs(g[2]) && q1 != 0.0 && q2 != 0.0) {
        double l1 = exp(q1 * h), l2 = exp(q2 * h);
        double c1 = (g[0] * q1 + g[1]) / (q1 - q2) * (l1 - 1.0) / q1;
        double c2 = (g[0] * q2 + g[1]) / (q2 - q1) * (l2 - 1.0) / q2;
        arx[0] = -(l1 + l2);
        arx[1] = l1 * l2;
        arx[2] = c1 + c2;
        arx[3] = -(c1 * l2 + c2 * l1);
        return;
    }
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
    const double *g = d->model;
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
    double t = d->start_time + (double)sample * d->sample_time;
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

/* v clamped to the amplifier's range [v_min, v_max] (infinite: none) with anti-windup: the
 * velocity form continues from the clamped v(k-1); the shared one integrates only while v is
 * within the range or the error drives it back (conditional integration) */
static double bankStep(ModelData *d, int index, double e) {
    double kp = d->kp_act[index], ki_t = d->ki_act[index] * d->sample_time;
    if (d->integrator == INTEGRATOR_SHARED) {
        double v = kp * e + d->ctl.integral, increment = ki_t * e;
        if (v > d->v_max) {
            v = d->v_max;
            if (increment > 0.0) increment = 0.0;
        } else if (v < d->v_min) {
            v = d->v_min;
            if (increment < 0.0) increment = 0.0;
        }
        d->ctl.integral += increment;
        return v;
    }
    double v = d->ctl.bank_v_prev + kp * (e - d->ctl.bank_e_prev) + ki_t * d->ctl.bank_e_prev;
    if (v > d->v_max) v = d->v_max;
    else if (v < d->v_min) v = d->v_min;
    d->ctl.bank_v_prev = v;
    d->ctl.bank_e_prev = e;
    return v;
}

/* ---- the selector, as cosim.supervisor.Supervisor ---- */

/* the state of one predicted trajectory: the plant model's (y, y(k-1), y(k-2), v(k-1), v(k-2)),
 * the controller's ([I] or [v(k-1), e(k-1)]) and the cost so far (um^2) */
typedef struct {
    double y, y1, y2, v1, v2, x0, x1, cost;
} Prediction;

/* the prediction `from` advanced over one slot of `length` samples from horizon sample j under
 * each PI of the bank, into next[0 .. N_CONTROLLERS - 1], driven by r_drive (Cpre r with the
 * pre-compensator, else r) and scored against r.  The PIs' trajectories are independent, so they
 * advance together, sample by sample: each is the same arithmetic, in the same order, as alone */
static void predictSlot(const ModelData *d, const Prediction *from, int j, int length,
                        const double r_drive[], const double r[], Prediction next[]) {
    const double a1d = d->arx[0], a2d = d->arx[1], b1d = d->arx[2], b2d = d->arx[3];
    const int incremental = d->predictor == PREDICTOR_INCREMENTAL;
    const int shared = d->integrator == INTEGRATOR_SHARED;
    double kp[N_CONTROLLERS], ki_t[N_CONTROLLERS];
    double y[N_CONTROLLERS], y1[N_CONTROLLERS], y2[N_CONTROLLERS], v1[N_CONTROLLERS],
        v2[N_CONTROLLERS], x0[N_CONTROLLERS], x1[N_CONTROLLERS], cost[N_CONTROLLERS];
    for (int i = 0; i < N_CONTROLLERS; i++) {
        kp[i] = d->kp_act[i], ki_t[i] = d->ki_act[i] * d->sample_time;
        y[i] = from->y, y1[i] = from->y1, y2[i] = from->y2, v1[i] = from->v1, v2[i] = from->v2;
        x0[i] = from->x0, x1[i] = from->x1, cost[i] = from->cost;
    }
    for (int n = 0; n < length; n++, j++) {
        for (int i = 0; i < N_CONTROLLERS; i++) {
            double e = r_drive[j] - y[i], v;
            if (shared) {
                v = x0[i] + kp[i] * e;
                x0[i] = x0[i] + ki_t[i] * e;
            } else {
                v = x0[i] + (ki_t[i] - kp[i]) * x1[i] + kp[i] * e;
                x0[i] = v;
                x1[i] = e;
            }
            double y_next;
            if (incremental) {
                /* (1 - q^-1) times the ARX: y's and v's increments from the measured level */
                y_next = (1.0 - a1d) * y[i] + (a1d - a2d) * y1[i] + a2d * y2[i] + b1d * v
                         + (b2d - b1d) * v1[i] - b2d * v2[i];
                y2[i] = y1[i];
                v2[i] = v1[i];
            } else {
                y_next = -a1d * y[i] - a2d * y1[i] + b1d * v + b2d * v1[i];
            }
            y1[i] = y[i];
            y[i] = y_next;
            v1[i] = v;
            double err = r[j + 1] - y_next;
            cost[i] += err * err;
        }
    }
    for (int i = 0; i < N_CONTROLLERS; i++) {
        Prediction *p = &next[i];
        p->y = y[i], p->y1 = y1[i], p->y2 = y2[i], p->v1 = v1[i], p->v2 = v2[i];
        p->x0 = x0[i], p->x1 = x1[i], p->cost = cost[i];
    }
}

/* the predicted costs (sum of squared errors, um^2) of every sequence that continues `from` at
 * slot l (horizon sample j), written at costs[prefix * M^(SP - l) ...] in lexicographic order;
 * sequences share the prediction of their common first slots, which is computed once (the same
 * arithmetic, in the same order, as simulating each sequence from the start) */
static void sequenceCosts(const ModelData *d, const Prediction *from, int l, int j, int32_t prefix,
                          const double r_drive[], const double r[], double costs[]) {
    if (l == d->slots) {
        costs[prefix] = from->cost;
        return;
    }
    Prediction next[N_CONTROLLERS];
    predictSlot(d, from, j, d->slot_length[l], r_drive, r, next);
    for (int i = 0; i < N_CONTROLLERS; i++)
        sequenceCosts(d, &next[i], l + 1, j + d->slot_length[l], prefix * N_CONTROLLERS + i,
                      r_drive, r, costs);
}

static void decide(ModelData *d, const double r_drive[], const double r[], double y_now) {
    double costs[MAX_SEQUENCES];
    Prediction start = {y_now, d->ctl.y_prev, d->ctl.y_prev2, d->ctl.v_prev, d->ctl.v_prev2,
                        0.0, 0.0, 0.0};
    if (d->integrator == INTEGRATOR_SHARED) {
        start.x0 = d->ctl.integral;
    } else {
        start.x0 = d->ctl.bank_v_prev;
        start.x1 = d->ctl.bank_e_prev;
    }
    sequenceCosts(d, &start, 0, 0, 0, r_drive, r, costs);
    double best_cost = INFINITY, stay_cost = INFINITY;
    int32_t best = 0;
    int32_t per_first = d->sequences / N_CONTROLLERS;
    for (int32_t s = 0; s < d->sequences; s++) {
        double cost = costs[s];
        if (cost < best_cost) {
            best_cost = cost;
            best = s;
        }
        if (s / per_first == d->ctl.active && cost < stay_cost) stay_cost = cost;
    }
    int32_t choice = best / per_first;
    if (choice != d->ctl.active &&
        best_cost >= d->keep_factor * stay_cost - TIE_ABS_UM2 * d->horizon)
        choice = d->ctl.active;
    d->ctl.active = choice;
    d->ctl.hold_left = d->decision == DECIDE_EVERY_SAMPLE ? 1 : d->slot_length[0];
}

/* ---- the phase pre-compensator, as cosim.design.precompensator and PrecompensatorBank ---- */

/* the closed loop T at w0 of the PI kp + ki/s (continuous design: T(j w0) on G(s)) or
 * kp + ki T/(z - 1) (sampled: T_d(e^{j w0 T}) on the ZOH G_d(z) = (b1d z + b2d) /
 * (z^2 + a1d z + a2d), times z^-delay) on the predictor's model */
static double complex cpreClosedLoop(const ModelData *d, double kp, double ki, double w0) {
    double complex loop;
    if (d->cpre_design == CPRE_CONTINUOUS) {
        const double *g = d->model;
        double complex s = I * w0;
        loop = (g[0] * s + g[1]) / (s * s + g[2] * s + g[3]) * (kp + ki / s);
    } else {
        const double *a = d->arx;
        double h = d->sample_time;
        double complex z = cexp(I * (w0 * h));
        double complex g_d = (a[2] * z + a[3]) / (z * z + a[0] * z + a[1]);
        for (int i = 0; i < d->cpre_delay; i++) g_d /= z;
        loop = g_d * (kp + ki * h / (z - 1.0));
    }
    return loop / (1.0 + loop);
}

/* n0, n1, d1 of Cpre(z) = (n0 + n1 z^-1) / (1 + d1 z^-1): k (s + b)/(s + a) with Cpre T = 1 at
 * w0, discretised by Tustin prewarped at w0; 0 when no real k, b exist */
static int cpreDesignOne(const ModelData *d, double kp, double ki, double out[3]) {
    double w0 = 2.0 * M_PI * d->cpre_frequency, a = d->cpre_pole;
    double complex q = (a + I * w0) / cpreClosedLoop(d, kp, ki, w0);
    double q_re = creal(q), q_im = cimag(q);
    if (!(q_im != 0.0) || !isfinite(q_re) || !isfinite(q_im)) return 0;
    double k = q_im / w0, b = q_re / k;
    double c = w0 / tan(w0 * d->sample_time / 2.0), den0 = c + a;
    out[0] = k * (c + b) / den0;
    out[1] = k * (b - c) / den0;
    out[2] = (a - c) / den0;
    return isfinite(out[0]) && isfinite(out[1]) && isfinite(out[2]);
}

/* every PI's Cpre for the model in use and the bank's gains (the shared one: the fast PI's);
 * kept unchanged when a design fails (returns 0) */
static int cpreDesign(ModelData *d) {
    double coef[N_CONTROLLERS][3];
    for (int i = 0; i < N_CONTROLLERS; i++) {
        int from = d->cpre_mode == CPRE_SHARED ? 0 : i;
        if (i > 0 && from == 0) {
            memcpy(coef[i], coef[0], sizeof coef[0]);
            continue;
        }
        if (!cpreDesignOne(d, d->kp_act[from], d->ki_act[from], coef[i])) return 0;
    }
    memcpy(d->cpre_coef, coef, sizeof coef);
    return 1;
}

/* the level the filter passes by: a sine's offset (Cpre filters r - offset; its DC gain is not 1),
 * as cosim.loop.signals.reference_offset_um; 0 for the other kinds and the input r */
static double cpreOffset(const ModelData *d) {
    return d->ref_kind == REF_SINE ? d->ref[REF_SINE_OFFSET] : 0.0;
}

/* Cpre r(k .. k + HP) with the Cpre of the PI active at the last sample: r(k) filtered (the
 * state advances), the later samples the same filter continued over the known reference */
static void cpreFilterAhead(ModelData *d, const double r[], double out[]) {
    const double *c = d->cpre_coef[d->ctl.active];
    const double offset = cpreOffset(d);
    /* the state as deviations from the offset */
    double r_prev = d->ctl.cpre_r_prev, out_prev = d->ctl.cpre_out_prev, out0 = 0.0;
    for (int j = 0; j <= d->horizon; j++) {
        double deviation = offset != 0.0 ? r[j] - offset : r[j];
        double filtered = c[0] * deviation + c[1] * r_prev - c[2] * out_prev;
        if (j == 0) {
            d->ctl.cpre_r_prev = deviation;
            out0 = filtered;
        }
        r_prev = deviation;
        out_prev = filtered;
        out[j] = offset != 0.0 ? filtered + offset : filtered;
    }
    d->ctl.cpre_out_prev = out0;
}

/* ---- the least-squares estimator ('onnx'), as cosim.estimators.graphs.build_ls_graph ---- */

/* Gaussian elimination without pivoting, in the order of estimator_graph._solve_unrolled */
static void solveUnrolled(double m[4][4], double rhs[4], double x[4]) {
    for (int k = 0; k < 4; k++)
        for (int i = k + 1; i < 4; i++) {
            double factor = m[i][k] / m[k][k];
            for (int j = k + 1; j < 4; j++) m[i][j] = m[i][j] - factor * m[k][j];
            rhs[i] = rhs[i] - factor * rhs[k];
        }
    for (int i = 3; i >= 0; i--) {
        double acc = rhs[i];
        for (int j = i + 1; j < 4; j++) acc = acc - m[i][j] * x[j];
        x[i] = acc / m[i][i];
    }
}

static double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* estimator_graph._analytic_map: th of (th2 q + th3)/(q^2 - th0 q - th1) -> p1, p2, z, k */
static void analyticMap(const double th[4], double T, double out[4]) {
    double disc = th[0] * th[0] + 4.0 * th[1];
    double root = sqrt(disc > 0.0 ? disc : 0.0);
    double l1 = clip((th[0] - root) * 0.5, EST_LAMBDA_MIN, EST_LAMBDA_MAX);
    double l2 = clip((th[0] + root) * 0.5, EST_LAMBDA_MIN, EST_LAMBDA_MAX);
    double inv_t = 1.0 / T;
    double p1 = log(l1) * inv_t, p2 = log(l2) * inv_t;
    double gap = l2 - l1 > 1e-9 ? l2 - l1 : 1e-9;
    double c1 = -((th[3] + th[2] * l1) / gap);
    double c2 = th[2] - c1;
    double r1 = c1 * p1 / (l1 - 1.0), r2 = c2 * p2 / (l2 - 1.0);
    double k = r1 + r2;
    double k_safe = fabs(k) < 1e-12 ? 1e-12 : k;
    double z = clip((r1 * p2 + r2 * p1) / k_safe, -1e7, 1e7);
    out[0] = p1;
    out[1] = p2;
    out[2] = z;
    out[3] = k;
}

/* the bias-compensated LS ARX(2,2) fit of the last L rows; the result rounded to float32 as the
 * ONNX file's params output is */
static void lsFit(ModelData *d) {
    enum { L = EST_WINDOW, N = EST_WINDOW - 2 };
    /* y(k-1), y(k-2), v(k-1), v(k-2), y(k) over the rows: on the stack (40 KB), one copy a
     * call; a static one was shared by every instance of the library, and two instances
     * fitting at the same time in two threads overwrote each other's data */
    double col[5][N];
    int64_t start = d->rows % L;
    for (int i = 0; i < N; i++) {
        const float *a = d->hist[(start + i) % L], *b = d->hist[(start + i + 1) % L],
                    *c = d->hist[(start + i + 2) % L];
        col[0][i] = b[0];
        col[1][i] = a[0];
        col[2][i] = b[1];
        col[3][i] = a[1];
        col[4][i] = c[0];
    }
    for (int j = 0; j < 5; j++) {
        double sum = 0.0;
        for (int i = 0; i < N; i++) sum += col[j][i];
        double mean = sum / N;
        for (int i = 0; i < N; i++) col[j][i] -= mean;
    }
    double gram[5][5];
    for (int a = 0; a < 5; a++)
        for (int b = a; b < 5; b++) {
            double sum = 0.0;
            for (int i = 0; i < N; i++) sum += col[a][i] * col[b][i];
            gram[a][b] = gram[b][a] = sum;
        }
    double sigma = EST_NOISE_STD_UM;
    double compensation = sigma * sigma * (double)(N - 1);
    double ridge = 1.0 * EST_RIDGE_PER_ROW * N;
    double m[4][4], rhs[4], th[4], params[4];
    for (int i = 0; i < 4; i++) {
        for (int j = 0; j < 4; j++) {
            double mask = (i == j && i < 2) ? 1.0 : 0.0;
            m[i][j] = (gram[i][j] - compensation * mask) + (i == j ? ridge : 0.0);
        }
        rhs[i] = gram[i][4];
    }
    solveUnrolled(m, rhs, th);
    analyticMap(th, EST_SAMPLE_TIME, params);
    for (int i = 0; i < 4; i++) d->est[i] = (double)(float)params[i];
    double p1 = d->est[0], p2 = d->est[1], z = d->est[2], gain = d->est[3];
    d->est_model[0] = gain; /* PlantModel.from_poles_zero_gain */
    d->est_model[1] = -gain * z;
    d->est_model[2] = -(p1 + p2);
    d->est_model[3] = p1 * p2;
    d->have_estimate = 1;
}

/* one complete row (y(t_j), the voltage over [t_j, t_j+1]); the fit when the count of rows is a
 * multiple of update_period and the window is full: the samples guardStep hands the estimate
 * on, so that it is the fit of the rows just before, whatever the window's length (as
 * cosim.estimators.runtime._WindowedEstimator) */
static void lsAddRow(ModelData *d, double y, double v) {
    float *row = d->hist[d->rows % EST_WINDOW];
    row[0] = (float)y;
    row[1] = (float)v;
    d->rows += 1;
    if (d->rows < EST_WINDOW || d->rows % d->update_period != 0) return;
    lsFit(d);
}

static void kalmanAddRow(ModelData *d, double y, double v);
static void guardAddRow(ModelData *d, double y, double v);

/* one complete row to the estimator and, with the physical guard, to its recent data (the
 * master's guard.observe and estimator.update of the same sample) */
static void estimatorAddRow(ModelData *d, double y, double v) {
    if (d->guard == GUARD_PHYSICAL) guardAddRow(d, y, v);
    if (d->estimator == ESTIMATOR_KALMAN)
        kalmanAddRow(d, y, v);
    else
        lsAddRow(d, y, v);
}

/* feed (y(k), v over [t_k-1, t_k]) as OnnxEstimator.update with v_lag_samples = 1 */
static void estimatorUpdate(ModelData *d, double y, double v_last) {
    if (d->have_pending) estimatorAddRow(d, d->pending_y, v_last);
    d->pending_y = y;
    d->have_pending = 1;
}

/* ---- the guard, as cosim.estimation.EstimateGuard with cosim.gap.nugap_second_order ---- */

/* exactly two open-RHP roots and none on the axis of s^4 + c3 s^3 + c2 s^2 + c1 s + c0
 * (Durand-Kerner iteration; the Python code takes companion-matrix eigenvalues) */
static int quarticHasTwoRhpRoots(double c3, double c2, double c1, double c0) {
    double complex z[4], seed = 0.4 + 0.9 * I;
    double scale0 = 1.0 + fabs(c3) + fabs(c2) + fabs(c1) + fabs(c0);
    for (int i = 0; i < 4; i++) z[i] = scale0 * cpow(seed, i);
    for (int it = 0; it < 2000; it++) {
        double change = 0.0;
        for (int i = 0; i < 4; i++) {
            double complex p = (((z[i] + c3) * z[i] + c2) * z[i] + c1) * z[i] + c0;
            double complex q = 1.0;
            for (int j = 0; j < 4; j++)
                if (j != i) q *= z[i] - z[j];
            double complex step = p / q;
            z[i] -= step;
            change = fmax(change, cabs(step));
        }
        if (change < 1e-15 * scale0) break;
    }
    double scale = 1.0;
    for (int i = 0; i < 4; i++) scale = fmax(scale, cabs(z[i]));
    int rhp = 0;
    for (int i = 0; i < 4; i++) {
        if (fabs(creal(z[i])) <= NUGAP_AXIS_TOL * scale) return 0;
        if (creal(z[i]) > NUGAP_AXIS_TOL * scale) rhp++;
    }
    return rhp == 2;
}

/* gap._second_order_winding_ok_scalar against the reference (b1, b0, a1, a0) = ref */
static int windingOk(const double g[4], const double ref[4]) {
    double b1 = g[0], b0 = g[1], a1 = g[2], a0 = g[3];
    double big_a = ref[2], big_b = ref[3];
    double c3 = a1 - big_a;
    double c2 = a0 - big_a * a1 + big_b - ref[0] * b1;
    double c1 = big_b * a1 - big_a * a0 + ref[1] * b1 - ref[0] * b0;
    double c0 = big_b * a0 + ref[1] * b0;
    double scale = fmax(pow(fabs(c0), 0.25), 1.0);
    if (fabs(c3) > 1e-9 * scale) {
        double r3 = c2 - c1 / c3;
        if (fabs(r3) > 1e-9 * scale * scale) {
            double r4 = c1 - c3 * c0 / r3;
            if (fabs(r4) > 1e-9 * scale * scale * scale &&
                fabs(c0) > 1e-9 * scale * scale * scale * scale && isfinite(r4)) {
                double column[5] = {1.0, c3, r3, r4, c0};
                int changes = 0;
                for (int k = 0; k < 4; k++) changes += (column[k] < 0) != (column[k + 1] < 0);
                return changes == 2;
            }
        }
    }
    return quarticHasTwoRhpRoots(c3, c2, c1, c0);
}

/* nu-gap of g to ref on the fixed grid, the maximum refined by a parabola */
static double nugapSecondOrder(const double g[4], const double ref[4]) {
    static const double omega[NUGAP_GRID_POINTS] = NUGAP_GRID;
    double kappa[NUGAP_GRID_POINTS];
    int top = 0;
    for (int i = 0; i < NUGAP_GRID_POINTS; i++) {
        double w = omega[i], w2 = w * w;
        double complex gr = (ref[1] + I * (ref[0] * w)) / ((ref[3] - w2) + I * (ref[2] * w));
        double complex gg = (g[1] + I * (w * g[0])) / ((g[3] - w2) + I * (w * g[2]));
        double complex diff = gg - gr;
        double dr = creal(diff), di = cimag(diff);
        kappa[i] = (dr * dr + di * di) /
                   ((1.0 + creal(gg) * creal(gg) + cimag(gg) * cimag(gg)) *
                    (1.0 + creal(gr) * creal(gr) + cimag(gr) * cimag(gr)));
        if (kappa[i] > kappa[top]) top = i;
    }
    double peak = kappa[top];
    if (top > 0 && top < NUGAP_GRID_POINTS - 1) {
        double left = kappa[top - 1], mid = kappa[top], right = kappa[top + 1];
        double curvature = fmin(left - 2.0 * mid + right, -1e-300);
        peak = fmax(mid - 0.125 * (left - right) * (left - right) / curvature, mid);
    }
    if (!windingOk(g, ref)) return 1.0;
    return sqrt(fmin(peak, 1.0));
}

/* EstimateGuard.plausible, then adapt_pi's precondition (a left-half-plane zero) */
static int plausible(const ModelData *d, const double g[4]) {
    for (int i = 0; i < 4; i++)
        if (!isfinite(g[i])) return 0;
    if (g[0] <= 0 || g[2] <= 0 || g[3] <= 0 || g[2] * g[2] < 4 * g[3]) return 0;
    if (!(nugapSecondOrder(g, d->nominal) <= d->max_nugap)) return 0;
    if (g[0] == 0 || g[1] == 0 || -g[1] / g[0] >= 0) return 0;
    return 1;
}

/* ---- the Kalman estimator, as cosim.estimators.kalman (KalmanEstimator: the block update of
 * build_kalman_graph, whose float64 reference is block_update) ---- */

/* c = [1, a1d, a2d, -b1d, -b2d] of the exact ZOH of exp(x), x = log(b1, b0, a1, a0)
 * (kalman.equation_error_coefficients) */
static void equationErrorCoefficients(const double x[4], double t, double c[5]) {
    double b1 = exp(x[0]), b0 = exp(x[1]), a1 = exp(x[2]), a0 = exp(x[3]);
    double disc = a1 * a1 / 4.0 - a0;
    double w = sqrt(fabs(disc)), wt = w * t;
    double cosine = disc >= 0.0 ? cosh(wt) : cos(wt);
    double sine = disc >= 0.0 ? sinh(wt) : sin(wt);
    double s_over_w = wt > 1e-8 ? sine / (w > 0.0 ? w : 1.0) : t;
    double decay = exp(-a1 * t / 2.0);
    double p11 = decay * (cosine - a1 / 2.0 * s_over_w);
    double p12 = decay * s_over_w;
    double p21 = -a0 * decay * s_over_w;
    double p22 = decay * (cosine + a1 / 2.0 * s_over_w);
    double q1 = (p11 - 1.0) * b1 + p12 * b0;
    double q2 = p21 * b1 + (p22 - 1.0) * b0;
    double g1 = -q2 / a0;
    double g2 = q1 - a1 / a0 * q2;
    c[0] = 1.0;
    c[1] = -(p11 + p22);
    c[2] = p11 * p22 - p12 * p21;
    c[3] = -g1;
    c[4] = -(p12 * g2 - p22 * g1);
}

/* J = dc/dx (5 x 4) by central differences of step h */
static void coefficientJacobian(const double x[4], double t, double h, double jac[5][4]) {
    for (int j = 0; j < 4; j++) {
        double xp[4], xm[4], cp[5], cm[5];
        memcpy(xp, x, sizeof xp);
        memcpy(xm, x, sizeof xm);
        xp[j] += h;
        xm[j] -= h;
        equationErrorCoefficients(xp, t, cp);
        equationErrorCoefficients(xm, t, cm);
        for (int i = 0; i < 5; i++) jac[i][j] = (cp[i] - cm[i]) / (2.0 * h);
    }
}

static double quadraticForm5(const double g[5][5], const double c[5]) {
    double sum = 0.0;
    for (int i = 0; i < 5; i++)
        for (int j = 0; j < 5; j++) sum += c[i] * g[i][j] * c[j];
    return sum;
}

/* Gauss-Jordan elimination without pivoting of [A | R] (4 x width, A SPD), in place: the
 * columns 4.. then hold A^-1 R (kalman._gauss_jordan) */
static void gaussJordan(double m[4][9], int width) {
    for (int k = 0; k < 4; k++) {
        double pivot[9], p = m[k][k];
        for (int j = 0; j < width; j++) pivot[j] = m[k][j] / p;
        for (int i = 0; i < 4; i++) {
            if (i == k) continue;
            double f = m[i][k];
            for (int j = 0; j < width; j++) m[i][j] -= f * pivot[j];
        }
        for (int j = 0; j < width; j++) m[k][j] = pivot[j];
    }
}

/* the filtered sensor noise's variance sigma^2 (1 - alpha) / (1 + alpha), um^2 */
static double kalmanNoiseVariance(const ModelData *d) {
    double a = exp(-d->kf_par[KF_LOWPASS] * d->sample_time), sigma = d->kf_par[KF_NOISE_STD];
    return sigma * sigma * ((1.0 - a) / (1.0 + a));
}

/* s2, the per-row equation-error variance that divides every block's information, um^2 */
static double kalmanRowVariance(const ModelData *d) {
    double e = d->kf_par[KF_EQ_STD];
    return e * e + 4.0 * kalmanNoiseVariance(d);
}

/* Q, the random walk's variance of each log-coefficient over one block */
static double kalmanWalkVariance(const ModelData *d) {
    double w = d->kf_par[KF_WALK_STD];
    return w * w * (double)d->kf_block_rows * d->sample_time;
}

/* the smallest and the largest eigenvalue of the first P0 + Q (P0 = prior^2 I + gain^2 on
 * b1, b0 together + pole^2 on a1, a0): prior^2 + Q along b1 - b0, plus 2 gain^2 along b1 + b0,
 * plus pole^2 on a1 and on a0 */
static void kalmanPriorEigenvalues(const ModelData *d, double *smallest, double *largest) {
    const double *p = d->kf_par;
    *smallest = p[KF_PRIOR_STD] * p[KF_PRIOR_STD] + kalmanWalkVariance(d);
    *largest = *smallest + fmax(2.0 * p[KF_GAIN_STD] * p[KF_GAIN_STD],
                                p[KF_POLE_STD] * p[KF_POLE_STD]);
}

/* the constants of KalmanSettings from the kalman.* parameters */
static void kalmanInitialize(ModelData *d) {
    const double *p = d->kf_par;
    double t = d->sample_time;
    d->kf_alpha = exp(-p[KF_LOWPASS] * t);
    d->kf_variance = kalmanNoiseVariance(d);
    d->kf_s2 = kalmanRowVariance(d);
    d->kf_walk_var = kalmanWalkVariance(d);
    double envelope = log(p[KF_ENVELOPE]);
    for (int i = 0; i < 4; i++) {
        d->kf_x0[i] = log(d->nominal[i]);
        d->kf_x_low[i] = d->kf_x0[i] - envelope;
        d->kf_x_high[i] = d->kf_x0[i] + envelope;
        d->kf_x[i] = d->kf_x0[i];
        d->kf_tail[i] = 0.0;
    }
    double prior = p[KF_PRIOR_STD] * p[KF_PRIOR_STD], gain = p[KF_GAIN_STD] * p[KF_GAIN_STD];
    double pole = p[KF_POLE_STD] * p[KF_POLE_STD];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) {
            double v = (i == j ? prior : 0.0) + (i < 2 && j < 2 ? gain : 0.0) +
                       (i == j && i >= 2 ? pole : 0.0);
            d->kf_p[4 * i + j] = v;
        }
    d->kf_count = 0;
}

/* one filter update from the block's rows (the graph's: rows as float32, low-pass, the
 * excitation test, Gram minus the filtered noise, Huber weight, Gauss-Newton step in
 * information form, step share) */
static void kalmanBlock(ModelData *d) {
    int n = d->kf_block_rows;
    double a = d->kf_alpha, t = d->sample_time;
    double yf1 = d->kf_tail[0], yf2 = d->kf_tail[1], vf1 = d->kf_tail[2], vf2 = d->kf_tail[3];
    double gram[5][5] = {{0.0}}, increments = 0.0;
    for (int j = 0; j < n; j++) {
        double y = (double)(float)d->kf_rows[j][0], v = (double)(float)d->kf_rows[j][1];
        double yf = a * yf1 + (1.0 - a) * y, vf = a * vf1 + (1.0 - a) * v;
        double row[5] = {yf, yf1, yf2, vf1, vf2};
        double step = yf - yf1;
        increments += step * step;
        for (int r = 0; r < 5; r++)
            for (int c = 0; c < 5; c++) gram[r][c] += row[r] * row[c];
        yf2 = yf1;
        yf1 = yf;
        vf2 = vf1;
        vf1 = vf;
    }
    d->kf_tail[0] = yf1;
    d->kf_tail[1] = yf2;
    d->kf_tail[2] = vf1;
    d->kf_tail[3] = vf2;
    /* the excitation test: the output increments' energy against the noise's share
     * (KF_EXCITATION_MIN; never refused without a known noise):
     * a block not used leaves x and takes the random walk, P + Q */
    if (!(increments >= d->kf_variance * (KF_EXCITATION_MIN * ((double)n * 2.0 * (1.0 - a))))) {
        for (int i = 0; i < 4; i++) d->kf_p[4 * i + i] += d->kf_walk_var;
        return;
    }
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            gram[r][c] -= d->kf_variance * ((double)n * pow(a, abs(r - c)));
    double s2 = d->kf_s2, *x = d->kf_x;
    double c0[5], jac[5][4];
    equationErrorCoefficients(x, t, c0);
    coefficientJacobian(x, t, KF_FD_STEP, jac);
    double error = quadraticForm5(gram, c0);
    double z = sqrt((error > 0.0 ? error : 0.0) / (s2 * (double)n));
    double weight = z > KF_ROBUST_KAPPA ? KF_ROBUST_KAPPA / z : 1.0;
    double scale = weight / s2, jg[4][5], info[4][4], grad[4];
    for (int i = 0; i < 4; i++)
        for (int c = 0; c < 5; c++) {
            double sum = 0.0;
            for (int r = 0; r < 5; r++) sum += jac[r][i] * gram[r][c];
            jg[i][c] = sum;
        }
    for (int i = 0; i < 4; i++) {
        for (int j = 0; j < 4; j++) {
            double sum = 0.0;
            for (int c = 0; c < 5; c++) sum += jg[i][c] * jac[c][j];
            info[i][j] = sum * scale;
        }
        double sum = 0.0;
        for (int c = 0; c < 5; c++) sum += jg[i][c] * c0[c];
        grad[i] = sum * scale;
    }
    double m[4][9], p_inv[4][4];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) {
            m[i][j] = d->kf_p[4 * i + j] + (i == j ? d->kf_walk_var : 0.0);
            m[i][4 + j] = i == j ? 1.0 : 0.0;
        }
    gaussJordan(m, 8);
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) p_inv[i][j] = m[i][4 + j];
    for (int i = 0; i < 4; i++) {
        for (int j = 0; j < 4; j++) m[i][j] = p_inv[i][j] + info[i][j];
        m[i][4] = grad[i];
    }
    gaussJordan(m, 5);
    double largest = 1e-300;
    for (int i = 0; i < 4; i++) largest = fmax(largest, fabs(m[i][4]));
    double share = fmin(KF_STEP_MAX_LOG / largest, 1.0);
    for (int i = 0; i < 4; i++) {
        for (int j = 0; j < 4; j++) {
            m[i][j] = p_inv[i][j] + share * info[i][j];
            m[i][4 + j] = i == j ? 1.0 : 0.0;
        }
        m[i][8] = share * grad[i];
    }
    gaussJordan(m, 9);
    for (int i = 0; i < 4; i++) {
        for (int j = 0; j < 4; j++) d->kf_p[4 * i + j] = (m[i][4 + j] + m[j][4 + i]) * 0.5;
        x[i] = fmin(fmax(x[i] - m[i][8], d->kf_x_low[i]), d->kf_x_high[i]);
    }
}

/* the raw estimate b1, b0, a1, a0 (and its p1, p2, z, k outputs) from the filter's x */
static void kalmanEstimate(ModelData *d) {
    for (int i = 0; i < 4; i++) d->est_model[i] = exp(d->kf_x[i]);
    const double *g = d->est_model;
    double disc = g[2] * g[2] - 4.0 * g[3];
    double root = disc >= 0.0 ? sqrt(disc) : NAN;
    d->est[0] = (-g[2] - root) / 2.0;
    d->est[1] = (-g[2] + root) / 2.0;
    d->est[2] = -g[1] / g[0];
    d->est[3] = g[0];
    d->have_estimate = 1;
}

static void kalmanAddRow(ModelData *d, double y, double v) {
    d->kf_rows[d->kf_count][0] = y;
    d->kf_rows[d->kf_count][1] = v;
    d->kf_count += 1;
    if (d->kf_count < d->kf_block_rows) return;
    d->kf_count = 0;
    kalmanBlock(d);
    kalmanEstimate(d);
}

/* ---- the physical guard, as cosim.estimators.guard.ModelGuard ---- */

/* the window's filtered sensor noise's variance sigma^2 (1 - alpha) / (1 + alpha), um^2 */
static double guardNoiseVariance(const ModelData *d) {
    double a = exp(-d->gd_par[GD_LOWPASS] * d->sample_time), sigma = d->gd_par[GD_NOISE_STD];
    return sigma * sigma * (1.0 - a) / (1.0 + a);
}

/* the evidence floor of one row: equation_error_std_um^2 + 4 x the filtered noise's variance,
 * um^2 (window_rows of it is the floor of the whole window) */
static double guardFloorRow(const ModelData *d) {
    double e = d->gd_par[GD_EQ_STD];
    return e * e + 4.0 * guardNoiseVariance(d);
}

static void guardInitialize(ModelData *d) {
    const double *p = d->gd_par;
    double t = d->sample_time;
    d->gd_alpha = exp(-p[GD_LOWPASS] * t);
    d->gd_noise_var = guardNoiseVariance(d);
    d->gd_floor_row = guardFloorRow(d);
    d->gd_floor = (double)d->gd_window * d->gd_floor_row;
    d->gd_envelope = log(p[GD_ENVELOPE]);
    d->gd_steps[0] = p[GD_STEP_MAX_B1];
    d->gd_steps[1] = d->gd_steps[2] = d->gd_steps[3] = p[GD_STEP_MAX];
    for (int i = 0; i < 4; i++) d->gd_x0[i] = log(d->nominal[i]);
    memset(d->gd_ring, 0, sizeof d->gd_ring);
    d->gd_rows = 0;
    d->gd_yf = d->gd_vf = 0.0;
}

/* RecentData.observe's completed row (y(t_j), the voltage over [t_j, t_j+1]), low-passed */
static void guardAddRow(ModelData *d, double y, double v) {
    double a = d->gd_alpha;
    d->gd_yf = a * d->gd_yf + (1.0 - a) * y;
    d->gd_vf = a * d->gd_vf + (1.0 - a) * v;
    int64_t size = d->gd_window + 2;
    d->gd_ring[d->gd_rows % size][0] = d->gd_yf;
    d->gd_ring[d->gd_rows % size][1] = d->gd_vf;
    d->gd_rows += 1;
}

/* RecentData.gram minus the window's noise autocovariance: rows [yf(j), yf(j-1), yf(j-2),
 * vf(j-1), vf(j-2)] of the newest `rows` (<= window_rows) of the filtered rows (zeros before
 * they exist) */
static void guardWindowGram(const ModelData *d, int64_t rows, double gram[5][5]) {
    int64_t size = d->gd_window + 2, count = rows + 2;
    memset(gram, 0, 25 * sizeof(double));
    double y[3] = {0, 0, 0}, v[3] = {0, 0, 0}; /* y[0] newest */
    for (int64_t m = 0; m < count; m++) {
        int64_t j = d->gd_rows - count + m;
        double yj = 0.0, vj = 0.0;
        if (j >= 0) {
            yj = d->gd_ring[j % size][0];
            vj = d->gd_ring[j % size][1];
        }
        y[2] = y[1];
        y[1] = y[0];
        y[0] = yj;
        v[2] = v[1];
        v[1] = v[0];
        v[0] = vj;
        if (m < 2) continue;
        double row[5] = {y[0], y[1], y[2], v[1], v[2]};
        for (int r = 0; r < 5; r++)
            for (int c = 0; c < 5; c++) gram[r][c] += row[r] * row[c];
    }
    double a = d->gd_alpha;
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            gram[r][c] -= d->gd_noise_var * pow(a, abs(r - c)) * (double)rows;
}

/* eigen-decomposition of a symmetric 4 x 4 (cyclic Jacobi), eigenvalues ascending, vectors as
 * columns (numpy.linalg.eigh) */
static void symmetricEigen4(const double a_in[4][4], double values[4], double vectors[4][4]) {
    double a[4][4], v[4][4];
    memcpy(a, a_in, sizeof a);
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) v[i][j] = i == j ? 1.0 : 0.0;
    for (int sweep = 0; sweep < 100; sweep++) {
        double off = 0.0, total = 0.0;
        for (int i = 0; i < 4; i++)
            for (int j = 0; j < 4; j++) {
                total += a[i][j] * a[i][j];
                if (i != j) off += a[i][j] * a[i][j];
            }
        if (off <= 1e-32 * total || off == 0.0) break;
        for (int p = 0; p < 3; p++)
            for (int q = p + 1; q < 4; q++) {
                if (a[p][q] == 0.0) continue;
                double theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                double t = (theta >= 0.0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
                for (int k = 0; k < 4; k++) {
                    double akp = a[k][p], akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 4; k++) {
                    double apk = a[p][k], aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for (int k = 0; k < 4; k++) {
                    double vkp = v[k][p], vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
    }
    int order[4] = {0, 1, 2, 3};
    for (int i = 1; i < 4; i++)
        for (int j = i; j > 0 && a[order[j]][order[j]] < a[order[j - 1]][order[j - 1]]; j--) {
            int tmp = order[j];
            order[j] = order[j - 1];
            order[j - 1] = tmp;
        }
    for (int i = 0; i < 4; i++) {
        values[i] = a[order[i]][order[i]];
        for (int k = 0; k < 4; k++) vectors[k][i] = v[k][order[i]];
    }
}

/* ModelGuard.informed_change: the change projected onto the directions the window informs */
static int informedChange(const ModelData *d, const double gram[5][5], const double jac[5][4],
                          const double change[4], double floor_um2, double out[4]) {
    double jg[4][5], info[4][4], values[4], vectors[4][4];
    for (int i = 0; i < 4; i++)
        for (int c = 0; c < 5; c++) {
            double sum = 0.0;
            for (int r = 0; r < 5; r++) sum += jac[r][i] * gram[r][c];
            jg[i][c] = sum;
        }
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) {
            double sum = 0.0;
            for (int c = 0; c < 5; c++) sum += jg[i][c] * jac[c][j];
            info[i][j] = sum;
        }
    double sym[4][4];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) sym[i][j] = 0.5 * (info[i][j] + info[j][i]);
    symmetricEigen4(sym, values, vectors);
    double step = fmin(fmin(d->gd_steps[0], d->gd_steps[1]), fmin(d->gd_steps[2], d->gd_steps[3]));
    double top = values[3] > 0.0 ? values[3] : 0.0;
    double bar = fmax(floor_um2, 1e-6 * top * step * step);
    int informed = 0;
    for (int i = 0; i < 4; i++) out[i] = 0.0;
    for (int e = 0; e < 4; e++) {
        if (!(values[e] * step * step > bar)) continue;
        informed += 1;
        double along = 0.0;
        for (int i = 0; i < 4; i++) along += vectors[i][e] * change[i];
        for (int i = 0; i < 4; i++) out[i] += vectors[i][e] * along;
    }
    return informed;
}

/* guard.cubic_roots_within: Jury's test of the cubic's roots within |z| < radius */
static int cubicRootsWithin(const double ch[4], double radius) {
    double c3 = ch[0] * radius * radius * radius, c2 = ch[1] * radius * radius,
           c1 = ch[2] * radius, c0 = ch[3];
    if (!(c3 > 0.0)) return 0;
    double at_one = c3 + c2 + c1 + c0, at_minus_one = -c3 + c2 - c1 + c0;
    return at_one > 0.0 && -at_minus_one > 0.0 && fabs(c0) < c3 &&
           fabs(c0 * c0 - c3 * c3) > fabs(c0 * c2 - c3 * c1);
}

/* guard.quartic_roots_within: the Schur-Cohn reduction of the quartic ch(radius w) to a cubic
 * with its roots inside the unit circle exactly when the quartic's are (and |c0| < c4) */
static int quarticRootsWithin(const double ch[5], double radius) {
    double c[5], scale = 1.0;
    for (int j = 4; j >= 0; j--) {
        c[j] = ch[j] * scale;
        scale *= radius;
    }
    if (!(c[0] > 0.0 && fabs(c[4]) < c[0])) return 0;
    double reduced[4];
    for (int j = 0; j < 4; j++) reduced[j] = c[0] * c[j] - c[4] * c[4 - j];
    return cubicRootsWithin(reduced, 1.0);
}

/* guard.bank_within_radius: every PI's closed-loop poles on g within the radius, on the loop
 * with guard.loop_delay_samples more samples of delay than the direct one (the cubic, or the
 * quartic of a master that applies v a step late) */
static int bankWithinRadius(const ModelData *d, const double g[4], const double kp[],
                            const double ki[], double radius) {
    double arx[4];
    discreteArx(g, d->sample_time, arx);
    double a1d = arx[0], a2d = arx[1], b1d = arx[2], b2d = arx[3];
    for (int i = 0; i < N_CONTROLLERS; i++) {
        double ki_t = ki[i] * d->sample_time;
        if (d->gd_loop_delay == 1) {
            double ch[5] = {1.0, a1d - 1.0, a2d - a1d + b1d * kp[i],
                            -a2d + b1d * (ki_t - kp[i]) + b2d * kp[i], b2d * (ki_t - kp[i])};
            if (!quarticRootsWithin(ch, radius)) return 0;
            continue;
        }
        double ch[4] = {1.0, a1d - 1.0 + b1d * kp[i],
                        a2d - a1d + b1d * (ki_t - kp[i]) + b2d * kp[i],
                        -a2d + b2d * (ki_t - kp[i])};
        if (!cubicRootsWithin(ch, radius)) return 0;
    }
    return 1;
}

/* ModelGuard._bank_ok: the bank adapted to the candidate (adapt_pi, truncate) stable within the
 * radius on the candidate and on the model in use */
static int bankOk(const ModelData *d, const double g[4]) {
    const double *n = d->nominal;
    double kp[N_CONTROLLERS], ki[N_CONTROLLERS];
    for (int i = 0; i < N_CONTROLLERS; i++) {
        double dc_ratio = (n[1] / n[3]) / (g[1] / g[3]);
        ki[i] = d->ki[i] * dc_ratio;
        kp[i] = d->kp[i] * n[0] / g[0];
        if (!(isfinite(kp[i]) && kp[i] > 0.0 && isfinite(ki[i]) && ki[i] > 0.0)) return 0;
    }
    double radius = d->gd_par[GD_RADIUS_MAX];
    return bankWithinRadius(d, g, kp, ki, radius) && bankWithinRadius(d, d->model, kp, ki, radius);
}

/* ModelGuard._supported: 1 and the candidate's log-coefficients in x_new, 0 (nothing the window
 * informs changes) or -1 (no evidence): the whole window, then, once it is full, its newest
 * half and quarter while they inform as much and the model in use fits them change_ratio
 * times worse per unit of y energy than the older rows */
static int guardSupported(const ModelData *d, const double g[4], const double x_used[4],
                          const double jac[5][4], const double c_used[5], double x_new[4]) {
    int64_t full = d->gd_window;
    int halvings = d->gd_rows >= full + 2 ? GD_RECENT_HALVINGS : 0;
    double change[4], projected[4], c_new[5], gram[5][5];
    double error_full = 0.0, yy_full = 0.0;
    int informed_full = 0;
    for (int i = 0; i < 4; i++) change[i] = log(g[i]) - x_used[i];
    for (int h = 0; h <= halvings; h++) {
        int64_t rows = full >> h;
        if (h > 0 && rows < 10) break;
        guardWindowGram(d, rows, gram);
        double floor_um2 = h == 0 ? d->gd_floor : (double)rows * d->gd_floor_row;
        double error_used = quadraticForm5(gram, c_used);
        int informed = informedChange(d, gram, jac, change, floor_um2, projected);
        if (h == 0) {
            error_full = error_used;
            yy_full = gram[0][0];
            informed_full = informed;
        } else if (informed < informed_full) {
            return -1;
        } else if (!(error_used * (yy_full - gram[0][0]) >
                     GD_CHANGE_RATIO * gram[0][0] * fmax(error_full - error_used, 0.0))) {
            return -1;
        }
        double largest = 0.0;
        for (int i = 0; i < 4; i++) {
            x_new[i] = x_used[i] + clip(projected[i], -d->gd_steps[i], d->gd_steps[i]);
            largest = fmax(largest, fabs(x_new[i] - x_used[i]));
        }
        if (largest < d->gd_par[GD_MIN_CHANGE]) {
            if (h == 0) return 0;
            continue;
        }
        equationErrorCoefficients(x_new, d->sample_time, c_new);
        if (quadraticForm5(gram, c_new) + floor_um2 <= error_used) return 1;
    }
    return -1;
}

/* ModelGuard.check: 1 and the candidate in out (accepted), 0 (no change worth an update), or
 * -1 (refused) */
static int physicalGuardCheck(const ModelData *d, const double g[4], double out[4]) {
    double x[4], x_used[4];
    for (int i = 0; i < 4; i++)
        if (!(isfinite(g[i]) && g[i] > 0.0)) return -1;
    for (int i = 0; i < 4; i++) {
        x[i] = log(g[i]);
        if (fabs(x[i] - d->gd_x0[i]) > d->gd_envelope) return -1;
    }
    double largest = 0.0;
    for (int i = 0; i < 4; i++) {
        x_used[i] = log(d->model[i]);
        largest = fmax(largest, fabs(x[i] - x_used[i]));
    }
    if (largest < d->gd_par[GD_MIN_CHANGE]) return 0;
    double jac[5][4], c_used[5];
    coefficientJacobian(x_used, d->sample_time, GD_FD_STEP, jac);
    equationErrorCoefficients(x_used, d->sample_time, c_used);
    int verdict = guardSupported(d, g, x_used, jac, c_used, x);
    if (verdict <= 0) return verdict;
    for (int i = 0; i < 4; i++) out[i] = exp(x[i]);
    if (!bankOk(d, out)) return -1;
    if (d->max_nugap < 1.0 && !(nugapSecondOrder(out, d->nominal) <= d->max_nugap)) return -1;
    return 1;
}

/* Supervisor.set_model: adapt the bank (adapt_pi, "truncate") and rebuild the predictor */
static void adaptTo(ModelData *d, const double g[4]) {
    const double *n = d->nominal;
    for (int i = 0; i < N_CONTROLLERS; i++) {
        double dc_ratio = (n[1] / n[3]) / (g[1] / g[3]);
        d->ki_act[i] = d->ki[i] * dc_ratio;
        d->kp_act[i] = d->kp[i] * n[0] / g[0];
    }
    memcpy(d->model, g, sizeof d->model);
    discreteArx(d->model, d->sample_time, d->arx);
    polesZeroGain(d);
}

/* the bank and the predictor adapted to g; with the pre-compensator, redesigned.  Returns 0
 * when that fails; then, as cosim.loop.master's _hand_on does, the hand-on is undone whole:
 * the bank and the predictor go back to the model in use (which the physical guard judges the
 * next estimate against), Cpre keeps its design for it, and the estimate counts as refused */
static int setModel(ModelData *d, const double g[4]) {
    double in_use[4];
    memcpy(in_use, d->model, sizeof in_use);
    adaptTo(d, g);
    if (d->cpre_mode == CPRE_OFF || cpreDesign(d)) return 1;
    adaptTo(d, in_use);
    return 0;
}

/* an accepted estimate to the bank, the predictor and Cpre: counted as an update, or as a
 * refusal when the pre-compensator cannot follow it */
static void adoptModel(ModelData *d, const double g[4]) {
    if (setModel(d, g)) d->updates += 1;
    else d->rejected += 1;
}

/* every update_period samples (k > 0): the newest estimate through the guard, and accepted, to
 * the bank and the predictor (the master's step 3, cosim.loop.master._hand_on) */
static void guardStep(ModelData *d, int64_t k) {
    if (!d->have_estimate || k == 0 || k % d->update_period != 0) return;
    double g[4];
    memcpy(g, d->est_model, sizeof g);
    if (d->guard == GUARD_PHYSICAL) {
        double candidate[4];
        int verdict = physicalGuardCheck(d, g, candidate);
        if (verdict < 0) d->rejected += 1;
        if (verdict <= 0) return; /* refused, or no change worth an update */
        adoptModel(d, candidate);
        return;
    }
    if (!plausible(d, g)) {
        d->rejected += 1;
        return;
    }
    adoptModel(d, g);
}

/* the master's step 3 for sample k (the estimator is fed before the controller decides) */
static void estimationStep(ModelData *d) {
    double v_last = d->est_v_source == EST_V_OWN_DIRECT ? d->v_cmd1
                  : d->est_v_source == EST_V_OWN_DELAYED ? d->v_cmd2 : d->v_applied;
    estimatorUpdate(d, d->y, v_last);
    guardStep(d, d->sample);
}

/* with delay compensation, the estimator's work of sample k + 1 at step k: its row is y(k) with
 * the voltage over [t_k, t_k+1] (the one published at t_k), both known at step k; after
 * sample k is computed again, before sample k + 1 (as the toolchain's master with
 * estimation_ahead, cosim.loop.master) */
static void estimationAheadStep(ModelData *d, double v_now) {
    estimatorAddRow(d, d->y, v_now);
    guardStep(d, d->sample + 1);
}

/* ---- one sample, and the delay compensation ---- */

/* sample k from y_now (um): decide when due, apply the active PI; returns v(k), r(k) in *r0
 * and Cpre r(k) (r(k) without the pre-compensator) in *rf0 */
static double controlSample(ModelData *d, int64_t k, double y_now, double *r0, double *rf0) {
    double r[MAX_HORIZON + 1], r_filtered[MAX_HORIZON + 1];
    r[0] = referenceAt(d, k);
    for (int j = 1; j <= d->horizon; j++) r[j] = referenceAt(d, k + j);
    const double *drive = r;
    if (d->cpre_mode != CPRE_OFF) {
        cpreFilterAhead(d, r, r_filtered);
        drive = r_filtered;
    }
    if (d->ctl.hold_left <= 0) decide(d, drive, r, y_now);
    d->ctl.hold_left -= 1;
    double v = bankStep(d, d->ctl.active, drive[0] - y_now);
    *rf0 = drive[0];
    d->ctl.y_prev2 = d->ctl.y_prev;
    d->ctl.v_prev2 = d->ctl.v_prev;
    d->ctl.y_prev = y_now;
    d->ctl.v_prev = v;
    *r0 = r[0];
    return v;
}

static void publish(ModelData *d, double v, double r0) {
    d->v_cmd2 = d->v_cmd1;
    d->v_cmd1 = v;
    d->v = v;
    d->controller = d->ctl.active;
    d->r_used = r0;
}

/* y(k+1) = -a1d y(k) - a2d y(k-1) + b1d v(k) + b2d v(k-1) + (y(k) - its prediction), with the
 * voltages the plant got over the last two steps (cosim.loop.compensation.DelayCompensator) */
static double predictNext(ModelData *d, double v_now, double v_before) {
    const double *a = d->arx;
    double error = d->have_pred ? d->y - d->y_pred : 0.0;
    double y_model = -a[0] * d->y - a[1] * d->y_meas_prev + a[2] * v_now + a[3] * v_before;
    d->y_pred = y_model;
    d->have_pred = 1;
    d->y_meas_prev = d->y;
    return y_model + error;
}

/* step k under a master that applies this step's output over [t_k+1, t_k+2]: sample k again
 * from the measured y(k) for the state (the plant has the voltage computed from the prediction),
 * the estimator's sample k + 1, then sample k + 1 from the predicted y(k+1), published */
static void compensatedStep(ModelData *d) {
    double v_now = d->v_cmd1, v_before = d->v_cmd2, r0, rf0;
    d->ctl = d->ctl_saved; /* the PIs, the selector and Cpre as after sample k - 1 */
    (void)controlSample(d, d->sample, d->y, &r0, &d->r_filtered);
    d->ctl.v_prev = v_now;
    d->ctl_saved = d->ctl;
    if (d->estimation) estimationAheadStep(d, v_now);
    double y_next = predictNext(d, v_now, v_before);
    double v = controlSample(d, d->sample + 1, y_next, &r0, &rf0);
    publish(d, v, r0);
}

/* with delay compensation, v(0) published as initialization ends: the direct loop's first
 * sample from the inputs then (y(0), r(0)), which a Jacobi master applies over [t_0, t_1]
 * (without it, 0: the direct loop's v(0) only when r(0) = y(0) = 0); the state stays the one
 * before sample 0, which step 0 computes again (cosim.loop.compensation.DelayCompensator
 * .initial_voltage) */
static void publishInitialOutput(ModelData *d) {
    double r0, rf0; /* y and r are finite: setFloat64 refuses anything else */
    double v = controlSample(d, 0, d->y, &r0, &rf0);
    publish(d, v, r0);
    d->ctl = d->ctl_saved;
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
    d->predictor = DEFAULT_PREDICTOR;
    d->hysteresis = DEFAULT_HYSTERESIS;
    d->v_min = DEFAULT_V_MIN;
    d->v_max = DEFAULT_V_MAX;
    d->ref_kind = DEFAULT_REF_KIND;
    memcpy(d->ref, ref, sizeof ref);
    d->estimation = DEFAULT_ESTIMATION;
    d->delay_compensation = DEFAULT_DELAY_COMPENSATION;
    d->update_period = DEFAULT_UPDATE_PERIOD;
    d->est_v_source = DEFAULT_EST_V_SOURCE;
    d->max_nugap = DEFAULT_MAX_NUGAP;
    d->estimator = DEFAULT_ESTIMATOR;
    d->guard = DEFAULT_GUARD;
    d->cpre_mode = DEFAULT_CPRE_MODE;
    d->cpre_design = DEFAULT_CPRE_DESIGN;
    d->cpre_frequency = DEFAULT_CPRE_FREQUENCY;
    d->cpre_pole = DEFAULT_CPRE_POLE;
    d->cpre_delay = DEFAULT_CPRE_DELAY;
    d->kf_block_rows = DEFAULT_KF_BLOCK_ROWS;
    static const double kf[N_KF_PARAMETERS] = {
        DEFAULT_KF_LOWPASS, DEFAULT_KF_PRIOR_STD, DEFAULT_KF_GAIN_STD, DEFAULT_KF_POLE_STD,
        DEFAULT_KF_WALK_STD, DEFAULT_KF_EQ_STD, DEFAULT_KF_ENVELOPE, DEFAULT_KF_NOISE_STD};
    memcpy(d->kf_par, kf, sizeof kf);
    d->gd_window = DEFAULT_GD_WINDOW;
    d->gd_loop_delay = DEFAULT_GD_LOOP_DELAY;
    static const double gd[N_GD_PARAMETERS] = {
        DEFAULT_GD_ENVELOPE, DEFAULT_GD_STEP_MAX, DEFAULT_GD_STEP_MAX_B1, 0.0,
        DEFAULT_GD_RADIUS_MAX, DEFAULT_GD_MIN_CHANGE, DEFAULT_GD_NOISE_STD, DEFAULT_GD_EQ_STD,
        DEFAULT_GD_LOWPASS};
    memcpy(d->gd_par, gd, sizeof gd);
    memcpy(d->model, nominal, sizeof nominal);
    polesZeroGain(d);
    for (int i = 0; i < 4; i++) d->est[i] = 0.0;
}

static Status refuse(ModelInstance *comp, const char *what) {
    logError(comp, "%s", what);
    return Error;
}

/* kalman.* by KF_* index, with their units, for the messages */
static const char *const kf_names[N_KF_PARAMETERS] = {
    "lowpass_rad_s", "prior_std_log", "gain_std_log", "pole_std_log", "walk_std_log_per_sqrt_s",
    "equation_error_std_um", "envelope_factor", "noise_std_um"};
static const char *const kf_units[N_KF_PARAMETERS] = {" rad/s", "", "", "", " /sqrt(s)", " um",
                                                      "", " um"};

/* the Kalman tuning the filter can run with (cosim.estimators.kalman; non-finite values are
 * refused as they are set): gain_std_log, pole_std_log, noise_std_um >= 0; lowpass_rad_s > 0
 * (at 0, alpha = 1 passes none of y and v: the filter never leaves G0); envelope_factor > 1;
 * prior_std_log and walk_std_log_per_sqrt_s >= 0 and not both 0, P0 + Q of a condition number
 * <= KF_MAX_PRIOR_CONDITION (singular P0 + Q: NaN, the estimate at the envelope's corner and
 * refused); equation_error_std_um >= 0 with s2 > 0 (s2 = 0: NaN, likewise) */
static Status validateKalmanTuning(ModelInstance *comp) {
    const ModelData *d = &comp->s.data;
    const double *p = d->kf_par;
    for (int i = 0; i < N_KF_PARAMETERS; i++)
        if (!(p[i] >= 0.0)) {
            logError(comp, "kalman.%s = %g%s: expected >= 0", kf_names[i], p[i], kf_units[i]);
            return Error;
        }
    if (!(p[KF_LOWPASS] > 0.0))
        return refuse(comp, "kalman.lowpass_rad_s = 0 rad/s: expected > 0 (a low-pass of corner 0 "
                      "passes none of y and v to the Kalman filter, which never leaves G0)");
    if (!(p[KF_ENVELOPE] > 1.0)) {
        logError(comp, "kalman.envelope_factor = %g: expected > 1 (each coefficient within G0 / "
                 "f .. G0 f)", p[KF_ENVELOPE]);
        return Error;
    }
    double smallest, largest;
    kalmanPriorEigenvalues(d, &smallest, &largest);
    if (!(smallest > 0.0 && smallest * KF_MAX_PRIOR_CONDITION >= largest)) {
        logError(comp, "kalman.prior_std_log = %g, kalman.walk_std_log_per_sqrt_s = %g /sqrt(s): "
                 "the filter's first covariance P0 + Q is singular to working precision "
                 "(condition number %g: smallest eigenvalue prior_std_log^2 + "
                 "walk_std_log_per_sqrt_s^2 x block_rows x T = %g, largest %g; expected <= %g: a "
                 "larger prior_std_log or walk_std_log_per_sqrt_s)", p[KF_PRIOR_STD],
                 p[KF_WALK_STD], smallest > 0.0 ? largest / smallest : INFINITY, smallest,
                 largest, KF_MAX_PRIOR_CONDITION);
        return Error;
    }
    if (!(kalmanRowVariance(d) > 0.0)) {
        logError(comp, "kalman.equation_error_std_um = %g um with kalman.noise_std_um = %g um: the "
                 "per-row equation-error variance s2 = equation_error_std_um^2 + 4 x the filtered "
                 "noise's variance is 0, and it divides every block's information (expected "
                 "an equation_error_std_um whose square is > 0, or noise_std_um > 0)",
                 p[KF_EQ_STD], p[KF_NOISE_STD]);
        return Error;
    }
    return OK;
}

/* guard.* Reals by GD_* index, with their units, for the messages (NULL: window_rows, an
 * Integer checked on its own) */
static const char *const gd_names[N_GD_PARAMETERS] = {
    "envelope_factor", "step_max_log", "step_max_log_b1", NULL, "closed_loop_radius_max",
    "min_change_log", "noise_std_um", "equation_error_std_um", "lowpass_rad_s"};
static const char *const gd_units[N_GD_PARAMETERS] = {"", "", "", "", "", "", " um", " um",
                                                      " rad/s"};

/* the smallest radius (to 1e-6) that holds the published bank's closed-loop poles on G0, on
 * the loop the guard checks (guard.loop_delay_samples); 2 when even that does not */
static double publishedBankRadius(const ModelData *d) {
    double lo = 0.0, hi = 2.0;
    if (!bankWithinRadius(d, d->nominal, d->kp, d->ki, hi)) return hi;
    while (hi - lo > 1e-6) {
        double mid = 0.5 * (lo + hi);
        if (bankWithinRadius(d, d->nominal, d->kp, d->ki, mid)) hi = mid;
        else lo = mid;
    }
    return hi;
}

/* guard.envelope_factor > 1 and wide enough for a change that counts (ln f > min_change_log:
 * the first update leaves G0, and every estimate inside the envelope differs from G0 by at
 * most ln f in each log-coefficient) */
static Status validateGuardEnvelope(ModelInstance *comp) {
    const double *p = comp->s.data.gd_par;
    if (!(p[GD_ENVELOPE] > 1.0)) {
        logError(comp, "guard.envelope_factor = %g: expected > 1 (each coefficient within G0 / f "
                 ".. G0 f)", p[GD_ENVELOPE]);
        return Error;
    }
    if (!(log(p[GD_ENVELOPE]) > p[GD_MIN_CHANGE])) {
        logError(comp, "guard.envelope_factor = %g with guard.min_change_log = %g: an estimate "
                 "inside the envelope differs from G0 by at most ln f = %g in every "
                 "log-coefficient, below the change that counts as an update, so none is ever "
                 "taken (expected ln(envelope_factor) > min_change_log, envelope_factor > %g)",
                 p[GD_ENVELOPE], p[GD_MIN_CHANGE], log(p[GD_ENVELOPE]), exp(p[GD_MIN_CHANGE]));
        return Error;
    }
    return OK;
}

/* the trust region: each step > 0 (ModelGuard.informed_change weighs every direction by the
 * smallest: at 0 none is informed and no estimate is ever taken), and min_change_log below
 * the larger step (a clipped change is at most that in every log-coefficient) */
static Status validateGuardSteps(ModelInstance *comp) {
    const double *p = comp->s.data.gd_par;
    for (int i = GD_STEP_MAX; i <= GD_STEP_MAX_B1; i++)
        if (!(p[i] > 0.0)) {
            logError(comp, "guard.%s = 0: expected > 0 (a trust region of 0 informs no direction "
                     "of the change: no estimate would ever be taken)", gd_names[i]);
            return Error;
        }
    double larger = fmax(p[GD_STEP_MAX], p[GD_STEP_MAX_B1]);
    if (!(p[GD_MIN_CHANGE] < larger)) {
        logError(comp, "guard.min_change_log = %g with guard.step_max_log = %g, "
                 "guard.step_max_log_b1 = %g: a change clipped to the trust region is at most "
                 "%g in every log-coefficient, never more than the change that counts as an "
                 "update, so no estimate would ever be taken (expected min_change_log < %g)",
                 p[GD_MIN_CHANGE], p[GD_STEP_MAX], p[GD_STEP_MAX_B1], larger, larger);
        return Error;
    }
    return OK;
}

/* the bank check's radius: 0 < r <= 1 (above 1 it takes an adapted bank with poles outside
 * the unit circle: an unstable loop); with the physical guard on, above the published bank's
 * own radius on G0 (below it, every estimate near G0 would be refused) */
static Status validateGuardRadius(ModelInstance *comp) {
    const ModelData *d = &comp->s.data;
    double r = d->gd_par[GD_RADIUS_MAX];
    if (!(r > 0.0 && r <= 1.0)) {
        logError(comp, "guard.closed_loop_radius_max = %g: expected 0 < radius <= 1 (a radius "
                 "above 1 passes an adapted bank with closed-loop poles outside the unit circle: "
                 "an unstable loop; 0 passes none)", r);
        return Error;
    }
    if (!(d->estimation && d->guard == GUARD_PHYSICAL) ||
        bankWithinRadius(d, d->nominal, d->kp, d->ki, r))
        return OK;
    double own = publishedBankRadius(d);
    logError(comp, "guard.closed_loop_radius_max = %g: the published bank's closed-loop poles "
             "on G0 reach |z| = %.6g (guard.loop_delay_samples = %d), so every estimate near G0 "
             "would be refused (expected a radius above %.6g, at most 1)", r, own,
             (int)d->gd_loop_delay, own);
    return Error;
}

/* the physical guard's limits that leave it a guard (cosim.estimators.guard.GuardSettings;
 * non-finite values are refused as they are set): every value >= 0; the envelope, the trust
 * region and the bank's radius as above; lowpass_rad_s > 0 (at 0 the window holds zeros and
 * informs nothing: no estimate is ever taken); an evidence floor > 0 (equation_error_std_um or
 * noise_std_um > 0: at 0 a candidate that fits the window better by any amount is taken, the
 * noise's fit included) */
static Status validateGuardTuning(ModelInstance *comp) {
    const ModelData *d = &comp->s.data;
    const double *p = d->gd_par;
    for (int i = 0; i < N_GD_PARAMETERS; i++)
        if (gd_names[i] != NULL && !(p[i] >= 0.0)) {
            logError(comp, "guard.%s = %g%s: expected >= 0", gd_names[i], p[i], gd_units[i]);
            return Error;
        }
    if (validateGuardEnvelope(comp) != OK || validateGuardSteps(comp) != OK ||
        validateGuardRadius(comp) != OK)
        return Error;
    if (!(p[GD_LOWPASS] > 0.0))
        return refuse(comp, "guard.lowpass_rad_s = 0 rad/s: expected > 0 (a low-pass of corner 0 "
                      "passes none of y and v to the recent-data window, which then informs no "
                      "direction: no estimate would ever be taken)");
    if (!(guardFloorRow(d) > 0.0)) {
        logError(comp, "guard.equation_error_std_um = %g um with guard.noise_std_um = %g um: the "
                 "evidence floor window_rows x (equation_error_std_um^2 + 4 x the filtered "
                 "noise's variance) is 0, so an estimate that fits the window better by any "
                 "amount, the noise's fit included, would be taken (expected an "
                 "equation_error_std_um whose square is > 0, or noise_std_um > 0)", p[GD_EQ_STD],
                 p[GD_NOISE_STD]);
        return Error;
    }
    return OK;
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
    if (d->predictor != PREDICTOR_LEVEL && d->predictor != PREDICTOR_INCREMENTAL)
        return refuse(comp, "predictor: expected 0 (level) or 1 (incremental)");
    if (!(d->hysteresis >= 0.0 && d->hysteresis < 1.0))
        return refuse(comp, "switch_hysteresis: expected 0 <= h < 1");
    if (!(d->v_min < d->v_max))
        return refuse(comp, "v_min, v_max: expected v_min < v_max (V; -INF, INF = no limit)");
    /* as a plants file's models (cosim.plant.data.plant_from_entry): a positive gain and a
     * zero in the left half plane; the PIs are adapted through C G0 / G, and the Kalman filter
     * and the physical guard work on log(b1, b0, a1, a0), NaN for a coefficient <= 0 */
    const double *g = d->nominal;
    if (!(isfinite(g[0]) && g[0] > 0.0 && isfinite(g[1]) && g[1] > 0.0 && g[2] > 0.0 &&
          g[3] > 0.0 && isfinite(g[2]) && isfinite(g[3]))) {
        logError(comp, "G0.* = (%g, %g, %g, %g): expected finite b1 > 0, b0 > 0 (a positive "
                 "gain and a zero in the left half plane), a1 > 0, a0 > 0 (stable)", g[0], g[1],
                 g[2], g[3]);
        return Error;
    }
    if (d->ref_kind < REF_INPUT || d->ref_kind > REF_SINE)
        return refuse(comp, "ref_kind: expected 0 input, 1 square, 2 step, 3 ramp or 4 sine");
    if (d->update_period < 1)
        return refuse(comp, "update_period_samples: expected an integer >= 1");
    if (d->est_v_source < EST_V_OWN_DIRECT || d->est_v_source > EST_V_INPUT)
        return refuse(comp, "estimator_v_source: expected 0 (own v(k-1)), 1 (own v(k-2)) or "
                      "2 (the input v_applied)");
    if (!(d->max_nugap >= 0.0 && d->max_nugap <= 1.0))
        return refuse(comp, "max_nugap: expected 0 <= limit <= 1");
    if (d->estimator != ESTIMATOR_LS && d->estimator != ESTIMATOR_KALMAN)
        return refuse(comp, "estimator: expected 0 (onnx, least squares) or 1 (kalman)");
    if (d->guard != GUARD_NUGAP && d->guard != GUARD_PHYSICAL)
        return refuse(comp, "guard: expected 0 (nugap) or 1 (physical)");
    if (d->kf_block_rows < 3 || d->kf_block_rows > KF_MAX_BLOCK) {
        logError(comp, "kalman.block_rows = %d: expected 3 .. %d", (int)d->kf_block_rows,
                 KF_MAX_BLOCK);
        return Error;
    }
    if (d->gd_window < 1 || d->gd_window > GD_MAX_WINDOW) {
        logError(comp, "guard.window_rows = %d: expected 1 .. %d", (int)d->gd_window,
                 GD_MAX_WINDOW);
        return Error;
    }
    if (d->gd_loop_delay != 0 && d->gd_loop_delay != 1)
        return refuse(comp, "guard.loop_delay_samples: expected 0 or 1");
    if (validateKalmanTuning(comp) != OK) return Error;
    if (validateGuardTuning(comp) != OK) return Error;
    if (d->estimation && fabs(d->sample_time - EST_SAMPLE_TIME) > STEP_TOL * EST_SAMPLE_TIME) {
        logError(comp, "sample_time = %g s with estimation = true refused: the estimator was built "
                 "for T = %g s", d->sample_time, EST_SAMPLE_TIME);
        return Error;
    }
    /* as the scenario's checks: a period the samples can represent (two a period at least) */
    if (d->ref_kind == REF_SQUARE && !(d->ref[REF_SQUARE_PERIOD] >= 2.0 * d->sample_time)) {
        logError(comp, "square_period = %g s: expected at least two samples a period (>= 2 x "
                 "sample_time = %g s)", d->ref[REF_SQUARE_PERIOD], 2.0 * d->sample_time);
        return Error;
    }
    if (d->ref_kind == REF_SINE && !(d->ref[REF_SINE_FREQUENCY] > 0.0 &&
                                     d->ref[REF_SINE_FREQUENCY] * d->sample_time <= 0.5)) {
        logError(comp, "sine_frequency = %g Hz: expected 0 < f at most the Nyquist frequency, "
                 "half the sample rate (%g Hz)", d->ref[REF_SINE_FREQUENCY],
                 0.5 / d->sample_time);
        return Error;
    }
    /* and the levels the scenario's checks refuse: a square whose high level is not above its
     * low one, a ramp that never reaches its final level (it was published at once) */
    if (d->ref_kind == REF_SQUARE && !(d->ref[REF_SQUARE_HIGH] > d->ref[REF_SQUARE_LOW])) {
        logError(comp, "square_high = %g um: expected above square_low = %g um",
                 d->ref[REF_SQUARE_HIGH], d->ref[REF_SQUARE_LOW]);
        return Error;
    }
    if (d->ref_kind == REF_RAMP && !isinf(d->ref[REF_RAMP_FINAL]) &&
        !((d->ref[REF_RAMP_FINAL] - d->ref[REF_RAMP_INITIAL]) * d->ref[REF_RAMP_SLOPE] > 0.0)) {
        logError(comp, "ramp_final = %g um is never reached by a ramp from ramp_initial = %g um "
                 "at ramp_slope = %g um/s (expected INF, no stop, or a final level beyond "
                 "ramp_initial in the slope's direction)", d->ref[REF_RAMP_FINAL],
                 d->ref[REF_RAMP_INITIAL], d->ref[REF_RAMP_SLOPE]);
        return Error;
    }
    if (d->cpre_mode < CPRE_OFF || d->cpre_mode > CPRE_PER_CONTROLLER)
        return refuse(comp, "precompensator: expected 0 (off), 1 (shared) or 2 (per_controller)");
    if (d->cpre_mode != CPRE_OFF) {
        if (d->cpre_design != CPRE_SAMPLED && d->cpre_design != CPRE_CONTINUOUS)
            return refuse(comp, "precompensator_design: expected 0 (sampled) or 1 (continuous)");
        if (!(d->cpre_frequency > 0.0 && d->cpre_frequency * d->sample_time < 0.5)) {
            logError(comp, "precompensator_frequency = %g Hz: expected 0 < f below the Nyquist "
                     "frequency %g Hz", d->cpre_frequency, 0.5 / d->sample_time);
            return Error;
        }
        if (!(d->cpre_pole > 0.0))
            return refuse(comp, "precompensator_pole: expected a pole > 0 (rad/s)");
        if (d->cpre_delay != 0 && d->cpre_delay != 1)
            return refuse(comp, "precompensator_delay_samples: expected 0 or 1");
    }
    return OK;
}

Status initializeModel(ModelInstance *comp) {
    ModelData *d = &comp->s.data;
    memcpy(d->model, d->nominal, sizeof d->model);
    memcpy(d->kp_act, d->kp, sizeof d->kp);
    memcpy(d->ki_act, d->ki, sizeof d->ki);
    discreteArx(d->model, d->sample_time, d->arx);
    polesZeroGain(d);
    double keep = 1.0 - d->hysteresis;
    d->keep_factor = keep * keep * (1.0 - TIE_REL);
    int32_t base = d->horizon / d->slots, extra = d->horizon % d->slots;
    for (int l = 0; l < d->slots; l++) d->slot_length[l] = base + (l < extra ? 1 : 0);
    d->sequences = 1;
    for (int l = 0; l < d->slots; l++) d->sequences *= N_CONTROLLERS;
    d->start_time = comp->s.time; /* the experiment's start time */
    d->sample = 0;
    d->ctl.integral = d->ctl.bank_v_prev = d->ctl.bank_e_prev = 0.0;
    d->ctl.y_prev = d->ctl.v_prev = d->ctl.y_prev2 = d->ctl.v_prev2 = 0.0;
    d->ctl.active = 0;
    d->ctl.hold_left = 0;
    d->v = 0.0;
    d->controller = 0;
    d->r_used = 0.0;
    d->v_cmd1 = d->v_cmd2 = 0.0;
    d->rejected = d->updates = 0;
    for (int i = 0; i < 4; i++) d->est[i] = 0.0;
    memset(d->hist, 0, sizeof d->hist);
    d->rows = 0;
    d->pending_y = 0.0;
    d->have_pending = d->have_estimate = 0;
    for (int i = 0; i < 4; i++) d->est_model[i] = 0.0;
    kalmanInitialize(d);
    guardInitialize(d);
    d->ctl.cpre_r_prev = d->ctl.cpre_out_prev = d->r_filtered = 0.0;
    if (d->cpre_mode != CPRE_OFF && !cpreDesign(d)) {
        logError(comp, "precompensator: no Cpre with a real zero exists at %g Hz on G0 with the "
                 "bank's gains (k = 0)", d->cpre_frequency);
        return Error;
    }
    if (d->cpre_mode != CPRE_OFF) {
        /* the filter at its steady state for r as held before t0, as
         * cosim.loop.signals.level_before_start_um and PrecompensatorBank.settle: a step's
         * initial and a square's low level, else r(0) (the input r: its value now) */
        const double *c = d->cpre_coef[d->ctl.active];
        double before = d->ref_kind == REF_STEP     ? d->ref[REF_STEP_INITIAL]
                        : d->ref_kind == REF_SQUARE ? d->ref[REF_SQUARE_LOW]
                                                    : referenceAt(d, 0);
        double deviation = before - cpreOffset(d);
        d->ctl.cpre_r_prev = deviation;
        d->ctl.cpre_out_prev = (c[0] + c[1]) / (1.0 + c[2]) * deviation;
    }
    if (d->estimator == ESTIMATOR_KALMAN) kalmanEstimate(d); /* the prior: G0 */
    d->ctl_saved = d->ctl;
    d->y_meas_prev = d->y_pred = 0.0;
    d->have_pred = 0;
    if (d->delay_compensation) publishInitialOutput(d);
    return OK;
}

bool isInput(ValueReference vr) { return vr == vr_r || vr == vr_y || vr == vr_v_applied; }

static double *float64Variable(ModelData *d, ValueReference vr) {
    if (vr >= vr_kp_base && vr < vr_kp_base + N_CONTROLLERS) return &d->kp[vr - vr_kp_base];
    if (vr >= vr_ki_base && vr < vr_ki_base + N_CONTROLLERS) return &d->ki[vr - vr_ki_base];
    if (vr >= vr_nominal_base && vr < vr_nominal_base + 4) return &d->nominal[vr - vr_nominal_base];
    if (vr >= vr_ref_base && vr < vr_ref_base + N_REF_PARAMETERS) return &d->ref[vr - vr_ref_base];
    if (vr >= vr_kf_base && vr < vr_kf_base + N_KF_PARAMETERS) return &d->kf_par[vr - vr_kf_base];
    if (vr >= vr_gd_base && vr < vr_gd_base + N_GD_PARAMETERS && vr != vr_gd_window)
        return &d->gd_par[vr - vr_gd_base];
    switch (vr) {
        case vr_r: return &d->r;
        case vr_y: return &d->y;
        case vr_v_applied: return &d->v_applied;
        case vr_max_nugap: return &d->max_nugap;
        case vr_sample_time: return &d->sample_time;
        case vr_hysteresis: return &d->hysteresis;
        case vr_v_min: return &d->v_min;
        case vr_v_max: return &d->v_max;
        case vr_cpre_frequency: return &d->cpre_frequency;
        case vr_cpre_pole: return &d->cpre_pole;
        default: return NULL;
    }
}

Status getFloat64(ModelInstance *comp, ValueReference vr, double *value) {
    ModelData *d = &comp->s.data;
    switch (vr) {
        case vr_time: *value = comp->s.time; return OK;
        case vr_v: *value = d->v; return OK;
        case vr_r_used: *value = d->r_used; return OK;
        case vr_r_filtered: *value = d->r_filtered; return OK;
        case vr_p1: *value = d->p1; return OK;
        case vr_p2: *value = d->p2; return OK;
        case vr_z: *value = d->z; return OK;
        case vr_k: *value = d->k; return OK;
        case vr_est_base: case vr_est_base + 1: case vr_est_base + 2: case vr_est_base + 3:
            *value = d->est[vr - vr_est_base];
            return OK;
        case vr_est_coef_base: case vr_est_coef_base + 1: case vr_est_coef_base + 2:
        case vr_est_coef_base + 3:
            *value = d->est_model[vr - vr_est_coef_base];
            return OK;
        case vr_model_coef_base: case vr_model_coef_base + 1: case vr_model_coef_base + 2:
        case vr_model_coef_base + 3:
            *value = d->model[vr - vr_model_coef_base];
            return OK;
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
    /* INF: a ramp with no final level; -INF / INF: no amplifier limit on that side */
    bool may_be_infinite = vr == vr_ref_base + REF_RAMP_FINAL ||
                           (vr == vr_v_min && value < 0.0) || (vr == vr_v_max && value > 0.0);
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
        case vr_predictor: return &d->predictor;
        case vr_ref_kind: return &d->ref_kind;
        case vr_update_period: return &d->update_period;
        case vr_est_v_source: return &d->est_v_source;
        case vr_estimator: return &d->estimator;
        case vr_guard: return &d->guard;
        case vr_kf_block_rows: return &d->kf_block_rows;
        case vr_gd_window: return &d->gd_window;
        case vr_gd_loop_delay: return &d->gd_loop_delay;
        case vr_cpre_mode: return &d->cpre_mode;
        case vr_cpre_design: return &d->cpre_design;
        case vr_cpre_delay: return &d->cpre_delay;
        default: return NULL;
    }
}

Status getInt32(ModelInstance *comp, ValueReference vr, int32_t *value) {
    ModelData *d = &comp->s.data;
    if (vr == vr_controller || vr == vr_rejected || vr == vr_updates) {
        *value = vr == vr_controller ? d->controller : vr == vr_rejected ? d->rejected : d->updates;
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

static bool *booleanVariable(ModelData *d, ValueReference vr) {
    switch (vr) {
        case vr_estimation: return &d->estimation;
        case vr_delay_compensation: return &d->delay_compensation;
        default: return NULL;
    }
}

Status getBoolean(ModelInstance *comp, ValueReference vr, bool *value) {
    bool *p = booleanVariable(&comp->s.data, vr);
    if (!p) {
        logError(comp, "unknown Boolean value reference %u", (unsigned)vr);
        return Error;
    }
    *value = *p;
    return OK;
}

Status setBoolean(ModelInstance *comp, ValueReference vr, bool value) {
    bool *p = booleanVariable(&comp->s.data, vr);
    if (!p) {
        logError(comp, "Boolean value reference %u cannot be set", (unsigned)vr);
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
static bool controlStateUsable(const ControlState *c) {
    return c->active >= 0 && c->active < N_CONTROLLERS && c->hold_left >= 0;
}

const char *discreteStateProblem(const ModelInstance *comp) {
    const ModelData *d = &comp->s.data;
    if (comp->s.state & (StartAndEnd | Instantiated | InitializationMode))
        return NULL; /* initializeModel sets the discrete state anew on leaving these */
    if (!controlStateUsable(&d->ctl) || !controlStateUsable(&d->ctl_saved))
        return "a controller index out of range";
    if (d->sample < 0 || d->rows < 0 || d->gd_rows < 0) return "a negative counter";
    if (d->kf_count < 0 || d->kf_count >= d->kf_block_rows) return "a Kalman block row out of range";
    if (!boolByte(&d->estimation) || !boolByte(&d->delay_compensation))
        return "a flag that is neither true nor false";
    int64_t sequences = 1, horizon = 0;
    for (int l = 0; l < d->slots; l++) {
        if (d->slot_length[l] < 1 || d->slot_length[l] > d->horizon)
            return "a slot length out of range";
        horizon += d->slot_length[l];
        sequences *= N_CONTROLLERS;
    }
    if (horizon != d->horizon || sequences != d->sequences)
        return "slots that do not make the horizon";
    return NULL;
}

void completedIntegratorStep(ModelInstance *comp) { (void)comp; }

/* A communication step of n samples (dt = n T, n >= 1; an importer's default output interval,
 * e.g. fmpy's): the controller runs its n samples in turn with the inputs held at their values at
 * the step's start, and publishes the last sample's outputs.  In a closed loop the plant then sees
 * the controller only every n T: the loop the toolchain's master runs needs dt = T. */
Status doStep(ModelInstance *comp, double dt) {
    ModelData *d = &comp->s.data;
    double ratio = dt / d->sample_time;
    double n_samples = floor(ratio + 0.5);
    if (isfinite(ratio) && n_samples > 1e9) {
        logError(comp, "communication step size %.17g refused: it spans more than 1e9 samples "
                 "of T = %g s; use shorter steps", dt, d->sample_time);
        return Error;
    }
    if (!(isfinite(ratio) && n_samples >= 1.0 &&
          fabs(dt - n_samples * d->sample_time) <= STEP_TOL * n_samples * d->sample_time)) {
        logError(comp, "communication step size %.17g refused: expected an integer multiple of "
                 "the sample time T = %g s", dt, d->sample_time);
        return Error;
    }
    if (!isfinite(d->y) || !isfinite(d->r) || !isfinite(d->v_applied)) {
        logError(comp, "inputs y = %g, r = %g, v_applied = %g refused: expected finite values",
                 d->y, d->r, d->v_applied);
        return Error;
    }
    for (int64_t i = 0; i < (int64_t)n_samples; i++) {
        if (d->delay_compensation) {
            compensatedStep(d);
        } else {
            if (d->estimation) estimationStep(d);
            double r0, v = controlSample(d, d->sample, d->y, &r0, &d->r_filtered);
            publish(d, v, r0);
        }
        d->sample += 1;
    }
    comp->s.time += dt;
    return OK;
}
