/* fingervib co-simulation kernel: the master's per-step loop in C (see fingervib/master_kernel.py).
 *
 * The FMU is instantiated, initialised and terminated by fmpy (FMU2Slave); these loops only make
 * the per-communication-step calls fmi2SetReal, fmi2DoStep, fmi2GetReal through the FMU's own
 * entry points, as the Python loops in fingervib.cosim do, so any FMI 2.0 co-simulation FMU
 * works. Written for the real-time factor: from Python the three calls and one small matrix
 * product cost ~5 us per step on a 2-core machine, more than the native finger FMU's step.
 *
 * Both return -1 when all n steps ran, else the index of the step that failed, with *which set to
 * 1 (fmi2SetReal), 2 (fmi2DoStep) or 3 (fmi2GetReal): the rows before it are complete.
 */
#include <stddef.h>

typedef int (*set_real_t)(void *, const unsigned int *, size_t, const double *);
typedef int (*do_step_t)(void *, double, double, int);
typedef int (*get_real_t)(void *, const unsigned int *, size_t, double *);

/* Open loop: row i of U (n x nu) is held over step i; the outputs at its end go to row i of Y. */
long fv_run_open(void *set_p, void *step_p, void *get_p, void *comp,
                 const unsigned int *vin, size_t nu, const unsigned int *vout, size_t ny,
                 const double *U, double *Y, long n, double t0, double dt, int *which) {
    set_real_t set_real = (set_real_t)set_p;
    do_step_t do_step = (do_step_t)step_p;
    get_real_t get_real = (get_real_t)get_p;
    long i;
    for (i = 0; i < n; i++) {
        double t = t0 + (double)i * dt;
        if (set_real(comp, vin, nu, U + (size_t)i * nu) > 1) { *which = 1; return i; }
        if (do_step(comp, t, dt, 1) > 1) { *which = 2; return i; }
        if (get_real(comp, vout, ny, Y + (size_t)i * ny) > 1) { *which = 3; return i; }
    }
    return -1;
}

/* Coupled loop (fingervib.cosim._Run, palm/arm block as one linear map): row i of R (width w)
 * is [u_i (nu) | q_i | y_i+1 (ny) | exogenous], the FMU reads u_i from the row's start and writes
 * y_i+1 at offset off_y; then row i+1's first mrows entries = M times row i from offset off_tail
 * (= nu). M (mrows rows) is in CSR form (rowptr, cols, vals): it is ~95 % zeros. */
long fv_run_coupled(void *set_p, void *step_p, void *get_p, void *comp,
                    const unsigned int *vin, size_t nu, const unsigned int *vout, size_t ny,
                    double *R, long n, long w, long off_y, long off_tail,
                    const int *rowptr, const int *cols, const double *vals, long mrows,
                    double t0, double dt, int *which) {
    set_real_t set_real = (set_real_t)set_p;
    do_step_t do_step = (do_step_t)step_p;
    get_real_t get_real = (get_real_t)get_p;
    long i, r;
    int q;
    for (i = 0; i < n; i++) {
        double *row = R + (size_t)i * w, *next = row + w;
        const double *tail = row + off_tail;
        double t = t0 + (double)i * dt;
        if (set_real(comp, vin, nu, row) > 1) { *which = 1; return i; }
        if (do_step(comp, t, dt, 1) > 1) { *which = 2; return i; }
        if (get_real(comp, vout, ny, row + off_y) > 1) { *which = 3; return i; }
        for (r = 0; r < mrows; r++) {
            double acc = 0.0;
            for (q = rowptr[r]; q < rowptr[r + 1]; q++) acc += vals[q] * tail[cols[q]];
            next[r] = acc;
        }
    }
    return -1;
}
