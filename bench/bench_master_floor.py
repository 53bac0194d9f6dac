"""Benchmark: the floor of a master loop in Python calling a C FMU through ctypes.

    python bench/bench_master_floor.py [--states 100 200 400] [--steps 20000]

Written before the native FMU existed, to see what a C FMU could reach behind a Python master
loop; ``bench/bench_system.py`` now measures the real ones (FingerFE_native.fmu, and the
master loop in C from ``fingervib.master_kernel``). This script compiles (gcc, into a temporary
directory) ``fmi2SetReal``, ``fmi2DoStep`` and ``fmi2GetReal`` with the FMI 2 signatures,
stepping a stable modal model (real 2×2 blocks, n states, m inputs, p outputs):

    x_k+1 = blockdiag(Ad) x_k + Bd u_k,   y = C x_k+1      (dense Bd, C)

and calls them from Python through ctypes with preallocated buffers, three calls per step, the
way ``fingervib.cosim`` does when the C master loop is unavailable (``FINGERVIB_MASTER=python``).
It prints, for each state count, side by side: the C step alone, the full loop, and the
real-time factor for 1 s at 20 kHz. The dynamics are a stand-in (random stable blocks): the
cost depends only on n, m and p.

Needs gcc; prints the machine's load, since other processes change these numbers several-fold.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

C_SOURCE = r"""
#include <stdlib.h>
#include <stddef.h>
static int N, M, P;
static double *a, *B, *C, *x, *u, *y;   /* a: N/2 blocks of 4, B: N x M, C: P x N */
int setup(int n, int m, int p, const double* a_, const double* B_, const double* C_) {
    N = n; M = m; P = p;
    a = malloc(sizeof(double) * 2 * n); B = malloc(sizeof(double) * n * m);
    C = malloc(sizeof(double) * p * n); x = calloc(n, sizeof(double));
    u = calloc(m, sizeof(double)); y = calloc(p, sizeof(double));
    for (int i = 0; i < 2 * n; i++) a[i] = a_[i];
    for (int i = 0; i < n * m; i++) B[i] = B_[i];
    for (int i = 0; i < p * n; i++) C[i] = C_[i];
    return 0;
}
int fmi2SetReal(void* c, const unsigned* vr, size_t n, const double* v) {
    for (size_t i = 0; i < n; i++) u[vr[i]] = v[i];
    return 0;
}
int fmi2DoStep(void* c, double t, double h, int flag) {
    for (int k = 0; k < N / 2; k++) {
        const double *ak = a + 4 * k, *b0 = B + 2 * k * M, *b1 = b0 + M;
        double x0 = x[2 * k], x1 = x[2 * k + 1];
        double n0 = ak[0] * x0 + ak[1] * x1, n1 = ak[2] * x0 + ak[3] * x1;
        for (int j = 0; j < M; j++) { n0 += b0[j] * u[j]; n1 += b1[j] * u[j]; }
        x[2 * k] = n0; x[2 * k + 1] = n1;
    }
    for (int i = 0; i < P; i++) {
        const double* ci = C + i * N; double s = 0.0;
        for (int k = 0; k < N; k++) s += ci[k] * x[k];
        y[i] = s;
    }
    return 0;
}
int fmi2GetReal(void* c, const unsigned* vr, size_t n, double* v) {
    for (size_t i = 0; i < n; i++) v[i] = y[vr[i]];
    return 0;
}
"""


def build_library(tmp: Path, n: int) -> ctypes.CDLL:
    """Compile the C source into ``tmp`` (one library per state count: the sizes are statics)."""
    src, lib = tmp / f"floor_{n}.c", tmp / f"libfloor_{n}.so"
    src.write_text(C_SOURCE)
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", str(src), "-o", str(lib)], check=True)
    return ctypes.CDLL(str(lib))


def stable_modal_blocks(n: int, dt: float, rng) -> np.ndarray:
    """n/2 real 2×2 blocks exp([[σ, ω], [−ω, σ]] dt) of poles σ ± iω in 10 Hz–5 kHz, ζ 0.05–0.3."""
    f = np.geomspace(10.0, 5000.0, n // 2)
    zeta = rng.uniform(0.05, 0.3, n // 2)
    sig, om = -zeta * 2 * np.pi * f, 2 * np.pi * f * np.sqrt(1 - zeta**2)
    e, c, s = np.exp(sig * dt), np.cos(om * dt), np.sin(om * dt)
    return np.stack([e * c, e * s, -e * s, e * c], axis=1).ravel()


def measure(lib, n: int, m: int, p: int, steps: int, dt: float, repeats: int = 3) -> tuple[float, float]:
    """Best-of-``repeats`` µs per step: (C doStep alone, the master's full step)."""
    rng = np.random.default_rng(0)
    a = stable_modal_blocks(n, dt, rng)
    B = rng.standard_normal((n, m)) * 1e-3
    C = rng.standard_normal((p, n)) * 1e-3
    dbl = ctypes.POINTER(ctypes.c_double)
    lib.setup.argtypes = [ctypes.c_int] * 3 + [dbl] * 3
    lib.setup(n, m, p, *(np.ascontiguousarray(z).ctypes.data_as(dbl) for z in (a, B, C)))
    set_real, do_step, get_real = lib.fmi2SetReal, lib.fmi2DoStep, lib.fmi2GetReal
    do_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
    set_real.argtypes = get_real.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t,
                                             ctypes.c_void_p]
    # the buffers of fingervib.cosim.FingerFmu.set_io
    in_vr = (ctypes.c_uint * m)(*range(m))
    in_val = (ctypes.c_double * m)()
    in_np = np.ctypeslib.as_array(in_val)
    out_vr = (ctypes.c_uint * p)(*range(p))
    out_val = (ctypes.c_double * p)()
    out_np = np.ctypeslib.as_array(out_val)
    comp = ctypes.c_void_p(0)
    U = np.sin(np.arange(steps) * 0.01)[:, None] * np.ones(m)
    ys = np.empty((steps, p))

    def c_only():
        for i in range(steps):
            do_step(comp, i * dt, dt, 1)

    def master():  # _Run.advance's fast path
        for i in range(steps):
            in_np[:] = U[i]
            set_real(comp, in_vr, m, in_val)
            do_step(comp, i * dt, dt, 1)
            get_real(comp, out_vr, p, out_val)
            ys[i] = out_np

    def best(fn):
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
        return min(t) / steps * 1e6
    return best(c_only), best(master)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", type=int, nargs="+", default=[100, 200, 400])
    ap.add_argument("--inputs", type=int, default=6, help="FMU inputs (handle_acc_*, mcp_acc_*)")
    ap.add_argument("--outputs", type=int, default=14, help="FMU outputs read per step")
    ap.add_argument("--steps", type=int, default=20000, help="steps per timing (20000 = 1 s at 20 kHz)")
    args = ap.parse_args(argv)
    if shutil.which("gcc") is None:
        print("gcc not found: nothing to measure")
        return 1
    dt = 1.0 / 20000.0
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; {args.inputs} inputs, "
          f"{args.outputs} outputs, {args.steps} steps of {dt:g} s")
    print(f"{'states':>7}{'C doStep us':>13}{'master us/step':>16}{'1 s at 20 kHz':>15}{'real-time x':>13}")
    with tempfile.TemporaryDirectory(prefix="bench_floor_") as tmp:
        for n in args.states:
            if n % 2:
                raise SystemExit(f"--states {n}: must be even (2x2 blocks)")
            lib = build_library(Path(tmp), n)
            c_us, full_us = measure(lib, n, args.inputs, args.outputs, args.steps, dt)
            wall = full_us * 1e-6 * 20000
            print(f"{n:>7}{c_us:>13.2f}{full_us:>16.2f}{wall:>13.3f} s{1.0 / wall:>13.1f}")
    print("target: >= 10x real time, i.e. <= 5 us per master step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
