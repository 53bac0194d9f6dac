/* fingervib co-simulation kernel: the master's per-step loop in C (see fingervib/master_kernel.py).
 *
 * The FMU is instantiated, initialised and terminated by fmpy (FMU2Slave); this loop only makes
 * the per-communication-step calls fmi2SetReal, fmi2DoStep, fmi2GetReal through the FMU's own
 * entry points, as the Python fallback of FingerFmu.run_rows does, so any FMI 2.0 co-simulation FMU
 * works. Written for the real-time factor: from Python the three calls and one small matrix
 * product cost ~5 us per step on a 2-core machine, more than the native finger FMU's step.
 *
 * It returns -1 when all n steps ran, else the index of the step that failed, with *which set to
 * 1 (fmi2SetReal), 2 (fmi2DoStep) or 3 (fmi2GetReal): the rows before it are complete.
 */
#include <stddef.h>

typedef int (*set_real_t)(void *, const unsigned int *, size_t, const double *);
typedef int (*do_step_t)(void *, double, double, int);
typedef int (*get_real_t)(void *, const unsigned int *, size_t, double *);

/* FingerFmu.run_rows: row i of R (width w) starts with the inputs u_i (nu) the FMU holds over
 * step i, and gets its outputs y_i+1 (ny) at offset off_y; then row i+1's first mrows entries =
 * M times row i from offset off_tail (= nu). mrows = 0 is the open loop (nothing after the step).
 * For the palm/arm coupling (fingervib.cosim._Run) a row is [u_i | q_i | y_i+1 | exogenous] and
 * M, in CSR form (rowptr, cols, vals), is ~95 % zeros. */
long fv_run_rows(void *set_p, void *step_p, void *get_p, void *comp,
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
