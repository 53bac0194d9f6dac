"""Benchmark: the parts of one Newton iteration of the static grip, before and after, in one run.

    OPENBLAS_NUM_THREADS=1 python bench/bench_newton_profile.py --preset coarse
    OPENBLAS_NUM_THREADS=1 python bench/bench_newton_profile.py --preset default --ramp 0.002

At a shipped preload state (``fingervib/preload_states/<preset>/preload_<G>N_*.npz``: contact
with sliding nodes, rotated end faces) it times each part of a Newton iteration on the
reference path (``StaticProblem.fast_assembly = False``: complex-step tangents, COO → CSR per
group, sparse Jᵀ K J, ``is_symmetric``; eager tangents in ``newton_solve``) and on the fast path
(closed-form tangents, fixed-pattern reduced assembly ``fe_core.reduced_assembly``, lazy
tangents), in the same process:

- element kernels per material group kind (Mooney–Rivlin u–p soft tissue, SVK bone/nail,
  neo-Hookean HCT), with the tangent; the P1disc pressure condensation
  (``preload.linear_solver``) is not used by the default P2–P0 and not timed;
- contact; reduction to the generalised coordinates (group sums, Jᵀ K J, rotations, lumped
  springs, the bordered flexion system); the symmetry test;
- PARDISO: analysis + numeric factorisation (phase 12), numeric only (22), the back-substitution
  with the solver's iterative refinement;
- a residual evaluation (what each line-search trial costs).

``--ramp Δψ`` then follows the flexion ramp from the state by Δψ rad with each path and
reports Newton iterations, tangents assembled and seconds per iteration. The machine is
shared: the load average is printed, parts are the best of ``--repeat`` runs.
"""
from __future__ import annotations

import argparse
import glob
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fe_core import nonlinear, solvers  # noqa: E402  (solvers: analysis counting)
from fe_core.contact import contact_response, node_contact  # noqa: E402
from fe_core.element_local import local_response  # noqa: E402
from fe_core.hyperelastic import group_response  # noqa: E402
from fe_core.mesh import MESH_PRESETS, cached_mesh  # noqa: E402
from fe_core.preload import PreloadState  # noqa: E402
from fe_core.preload.linear_solver import make_linear_solver  # noqa: E402
from fe_core.preload.state import _at_state  # noqa: E402
from fe_core.solvers import factorize, is_symmetric  # noqa: E402
from fingervib.config import load_config  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "fingervib" / "preload_states"


def best(f, repeat):
    t = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        t.append(time.perf_counter() - t0)
    return min(t), out


def kind(g):
    if g.formulation == "mixed_up":
        return "kernels: Mooney–Rivlin u–p (soft)"
    if type(g.material).__name__ == "LinearElastic":
        return "kernels: SVK (bone, nail)"
    return "kernels: neo-Hookean (HCT)"


def parts(setup, state, repeat):
    """{part: (reference s, fast s)} at the state."""
    prob = setup.problem
    rows = {}

    def add(name, old, new):
        o, n = rows.get(name, (0.0, 0.0))
        rows[name] = (o + old, n + new)

    with _at_state(setup, state) as (ctl, z):
        q = z[:-1]
        u = prob.full(q, 1.0)
        prob.fast_assembly = True
        ctl.residual_and_tangent(z, 1.0)          # builds the fixed pattern (once per setup)
        for g in prob.groups:
            t_old, _ = best(lambda: group_response(g, u, True), repeat)
            t_new, _ = best(lambda: local_response(g, u, True), repeat)
            add(kind(g), t_old, t_new)
        c = prob.contact
        t_old, _ = best(lambda: contact_response(u, c.X, c.node_dofs, c.areas, c.params,
                                                 c.history, True), repeat)
        t_new, _ = best(lambda: (node_contact(c.X + u[c.node_dofs], c.areas, c.params,
                                              c.history),
                                 np.bincount(c.node_dofs.ravel(), minlength=len(u))), repeat)
        add("contact", t_old, t_new)
        out = {}
        for fast in (False, True):
            prob.fast_assembly = fast
            t_rk, RK = best(lambda: ctl.residual_and_tangent(z, 1.0), repeat)
            t_r, _ = best(lambda: ctl.residual(z, 1.0), repeat)
            out[fast] = (t_rk, t_r, RK)
        prob.fast_assembly = True
        kern = sum(v[0] for k, v in rows.items() if k.startswith("kernels")), \
            sum(v[1] for k, v in rows.items() if k.startswith("kernels"))
        # the reduction is what the full residual + tangent costs beyond kernels and contact
        add("reduction Jᵀ K J (+ sums, rotations, border)",
            out[False][0] - kern[0] - rows["contact"][0],
            out[True][0] - kern[1] - rows["contact"][1])
        rows["= residual + tangent"] = (out[False][0], out[True][0])
        rows["residual only (one line-search trial)"] = (out[False][1], out[True][1])
        (R_old, K_old), (R_new, K_new) = out[False][2], out[True][2]
        t_old, _ = best(lambda: is_symmetric(K_old, 1e-10), repeat)
        perm = K_new.transpose_permutation
        t_new, _ = best(lambda: np.abs(K_new.data - K_new.data[perm]).max(), repeat)
        rows["symmetry test"] = (t_old, t_new)
        sym = is_symmetric(K_new, 1e-10)
        kw = dict(symmetric=sym, real_arithmetic=True)
        t12_old, f_old = best(lambda: factorize(K_old, "pardiso", **kw), 1)
        t12_new, f_new = best(lambda: factorize(K_new, "pardiso", **kw), 1)
        rows["factorisation: analysis + numeric (phase 12)"] = (t12_old, t12_new)
        prev = {"old": f_old, "new": f_new}

        def refac(key, K):
            prev[key] = factorize(K, "pardiso", previous=prev[key], **kw)
            assert prev[key].reused_analysis
            return prev[key]
        t22_old, t22_new = [], []
        for _ in range(repeat):       # alternating, against the shared machine's drift
            t22_old.append(best(lambda: refac("old", K_old), 1)[0])
            t22_new.append(best(lambda: refac("new", K_new), 1)[0])
        rows["factorisation: numeric only (phase 22)"] = (min(t22_old), min(t22_new))
        b = -R_new
        t_old, _ = best(lambda: prev["old"].solve(b), repeat)
        t_new, _ = best(lambda: prev["new"].solve(b), repeat)
        rows["back-substitution (phase 33, one)"] = (t_old, t_new)
        solver_old, solver_new = make_linear_solver("auto"), make_linear_solver("auto")
        solver_old(K_old, b)                               # analysis
        t_old, _ = best(lambda: solver_old(K_old, b), repeat)
        solver_new(K_new, b)
        t_new, _ = best(lambda: solver_new(K_new, b), repeat)
        rows["= linear solve (phase 22 + refined solves + checks)"] = (t_old, t_new)
        info = dict(n=K_new.shape[0], nnz=K_new.nnz, nnz_ref=K_old.nnz,
                    nnz_factors=prev["new"].nnz_factors, symmetric=sym,
                    dR=float(np.abs(R_new - R_old).max()),
                    dK=float(abs(K_new - K_old).max() / abs(K_old).max()))
    return rows, info


def ramp(setup, state, dpsi):
    """Newton iterations, tangents and seconds of the flexion ramp from the state by dpsi."""
    from fe_core.preload.ramp import _initial_history, _Record, _Runner
    from fe_core.contact import ContactHistory
    res = {}
    prob = setup.problem
    for fast in (False, True):
        prob.fast_assembly = fast
        nonlinear.LAZY_TANGENT = fast
        n_tan = [0]
        n_analysis = [0]
        orig = type(prob)._forces
        orig_init = solvers.PardisoFactorization.__init__

        def counting_init(self, *a, _orig=orig_init, **kw):
            _orig(self, *a, **kw)
            n_analysis[0] += not self.reused_analysis
        solvers.PardisoFactorization.__init__ = counting_init

        def counting(self, q, lf, need, _orig=orig):
            n_tan[0] += bool(need)
            return _orig(self, q, lf, need)
        type(prob)._forces = counting
        try:
            run = _Runner(setup)
            hist = ContactHistory(np.array(state.contact_multipliers_N, dtype=float),
                                  np.array(state.contact_stick_points_m, dtype=float))
            prob.set_history(hist)
            z = np.concatenate([np.asarray(state.q, float), [state.moment_scale_Nm]])
            start = _Record(state.mean_flexion_rad, state.moment_scale_Nm, state.grip_force_N,
                            z, hist, prob.contact_state(z[:-1], 0.0))
            t0 = time.perf_counter()
            rec = run.advance(start, state.mean_flexion_rad + dpsi)
            dt = time.perf_counter() - t0
            res[fast] = dict(seconds=dt, iterations=run.stats["iterations"],
                             steps=run.stats["steps"], cutbacks=run.stats["cutbacks"],
                             tangents=n_tan[0], factorisations=run.solver.memo["n_factor"],
                             analyses=n_analysis[0], grip=rec.grip)
        finally:
            type(prob)._forces = orig
            solvers.PardisoFactorization.__init__ = orig_init
            prob.fast_assembly = True
            nonlinear.LAZY_TANGENT = True
            prob.set_history(_initial_history(prob.contact))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="coarse", choices=sorted(MESH_PRESETS))
    ap.add_argument("--grip", type=float, default=15.0, help="shipped state to start from (N)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ramp", type=float, default=0.0,
                    help="also follow the ramp by this many rad of mean flexion with each path")
    ap.add_argument("--cache", default=".cache/bench_preload")
    args = ap.parse_args(argv)
    from fingervib.stages import preload as st_preload
    cfg = load_config()
    mesh = cached_mesh(cfg.geometry, MESH_PRESETS[args.preset], args.cache)
    setup = st_preload.preload_setup(cfg, mesh)
    files = glob.glob(str(SHIPPED / args.preset / f"preload_{args.grip:g}N_*.npz"))
    if not files:
        print(f"no shipped {args.preset} state at {args.grip:g} N")
        return 1
    state = PreloadState.load(files[0])
    print(f"preset {args.preset}, shipped {args.grip:g} N state ({state.grip_force_N:.2f} N), "
          f"{setup.T.shape[1] + 1} unknowns, load {os.getloadavg()[0]:.2f}, "
          f"MKL threads {os.environ.get('MKL_NUM_THREADS', 'default')}")
    t0 = time.perf_counter()
    rows, info = parts(setup, state, args.repeat)
    print(f"bordered tangent: n {info['n']}, nnz {info['nnz']} (reference {info['nnz_ref']}: "
          f"the fixed pattern keeps explicit zeros), LU factors nnz {info['nnz_factors']}, "
          f"symmetric {info['symmetric']}; fast − reference: max|ΔR| {info['dR']:.2g} N, "
          f"max|ΔK|/max|K| {info['dK']:.2g}")
    print(f"\n{'part':54s} {'before s':>9s} {'after s':>9s}")
    for k, (o, n) in rows.items():
        print(f"{k:54s} {o:9.3f} {n:9.3f}")
    print(f"(parts timed in {time.perf_counter() - t0:.0f} s; load {os.getloadavg()[0]:.2f})")
    if args.ramp > 0:
        res = ramp(setup, state, args.ramp)
        print(f"\nramp from the {args.grip:g} N state by {args.ramp:g} rad:")
        print(f"{'path':10s} {'iter':>5s} {'steps':>5s} {'cutb':>4s} {'tangents':>8s} "
              f"{'factor':>6s} {'analyses':>8s} {'wall s':>7s} {'s/iter':>7s} {'grip N':>8s}")
        for fast, r in res.items():
            print(f"{'after' if fast else 'before':10s} {r['iterations']:5d} {r['steps']:5d} "
                  f"{r['cutbacks']:4d} {r['tangents']:8d} {r['factorisations']:6d} "
                  f"{r['analyses']:8d} "
                  f"{r['seconds']:7.1f} {r['seconds'] / max(r['iterations'], 1):7.2f} "
                  f"{r['grip']:8.3f}")
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
