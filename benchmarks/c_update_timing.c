/* The controller FMU's own C code (fmus/controller/model.c, compiled with the config.h of the
 * case being timed), driven sample by sample with the measurements of a closed-loop run, each
 * part of a sample timed inside: what an estimate update costs in C, apart from the FMI calls and
 * the master.  Used by benchmarks/bench_loop.py (c_update_costs), which renders the sources,
 * compiles this file against them and checks that the replay gives the run's voltages and model
 * updates.
 *
 *     c_update_timing <y.f64> <steps> <repeats> <out.f64>
 *
 * y.f64: the run's y(k) (um, float64, steps values).  out.f64: per repeat and sample, COLUMNS
 * float64: ns in the estimator (estimatorUpdate: rows, Kalman block), ns in the guard step
 * (guard check, adaptation of the bank, predictor rebuild: guardStep), ns in the control sample
 * (controlSample + publish), the voltage v(k) (V), the updates and the refusals so far, and 1
 * when the sample's row completed a Kalman block (else 0).
 * The direct loop's sample, as doStep runs it without delay compensation (the estimator paired
 * with the FMU's own v(k-1): estimator_v_source 0).
 */
#define _POSIX_C_SOURCE 199309L
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "model.c"

/* the FMI layer's loggers (fmi2Functions.c), to stderr */
void logError(ModelInstance *comp, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fprintf(stderr, "%s: error: ", comp->instanceName);
    vfprintf(stderr, format, args);
    fputc('\n', stderr);
    va_end(args);
}

void logEvent(ModelInstance *comp, const char *format, ...) {
    (void)comp;
    (void)format;
}

#define COLUMNS 7

static double nowNs(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

static int replay(ModelInstance *comp, const double *y, long steps, double *out) {
    ModelData *d = &comp->s.data;
    setStartValues(comp);
    if (validateParameters(comp) != OK || initializeModel(comp) != OK) return 1;
    if (!d->estimation || d->delay_compensation || d->est_v_source != EST_V_OWN_DIRECT) {
        fprintf(stderr, "expected a design with estimation, without delay compensation, the "
                "estimator paired with the FMU's own v(k-1) (estimator_v_source 0)\n");
        return 1;
    }
    for (long k = 0; k < steps; k++) {
        double r0, *row = out + COLUMNS * k;
        int adds_row = d->have_pending;
        d->y = y[k];
        double t0 = nowNs();
        estimatorUpdate(d, d->y, d->v_cmd1);
        double t1 = nowNs();
        guardStep(d, d->sample);
        double t2 = nowNs();
        double v = controlSample(d, d->sample, d->y, &r0, &d->r_filtered);
        publish(d, v, r0);
        double t3 = nowNs();
        d->sample += 1;
        row[0] = t1 - t0;
        row[1] = t2 - t1;
        row[2] = t3 - t2;
        row[3] = v;
        row[4] = (double)d->updates;
        row[5] = (double)d->rejected;
        row[6] = d->estimator == ESTIMATOR_KALMAN && adds_row && d->kf_count == 0 ? 1.0 : 0.0;
    }
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 5) {
        fprintf(stderr, "usage: %s <y.f64> <steps> <repeats> <out.f64>\n", argv[0]);
        return 2;
    }
    char *end_steps, *end_repeats;
    long steps = strtol(argv[2], &end_steps, 10), repeats = strtol(argv[3], &end_repeats, 10);
    if (*end_steps != '\0' || *end_repeats != '\0' || steps < 1 || repeats < 1) {
        fprintf(stderr, "steps %s, repeats %s: expected integers >= 1\n", argv[2], argv[3]);
        return 2;
    }
    double *y = malloc(sizeof(double) * (size_t)steps);
    double *out = malloc(sizeof(double) * COLUMNS * (size_t)steps * (size_t)repeats);
    ModelInstance *comp = calloc(1, sizeof(ModelInstance));
    if (!y || !out || !comp) {
        fprintf(stderr, "cannot allocate the buffers of %ld steps x %ld repeats\n", steps, repeats);
        return 1;
    }
    FILE *f = fopen(argv[1], "rb");
    if (!f || fread(y, sizeof(double), (size_t)steps, f) != (size_t)steps) {
        fprintf(stderr, "%s: cannot read %ld float64 values\n", argv[1], steps);
        return 1;
    }
    fclose(f);
    comp->instanceName = "controller";
    for (long i = 0; i < repeats; i++)
        if (replay(comp, y, steps, out + COLUMNS * steps * i)) return 1;
    f = fopen(argv[4], "wb");
    if (!f || fwrite(out, sizeof(double), COLUMNS * (size_t)steps * (size_t)repeats, f) !=
                  COLUMNS * (size_t)steps * (size_t)repeats) {
        fprintf(stderr, "%s: cannot write the timings\n", argv[4]);
        return 1;
    }
    if (fclose(f) != 0) {
        fprintf(stderr, "%s: cannot write the timings\n", argv[4]);
        return 1;
    }
    free(y);
    free(out);
    free(comp);
    return 0;
}
