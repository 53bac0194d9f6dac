"""Issue 20 item 1, the nonlinear measurement: how far det F strays from 1 inside the elements
of a nearly incompressible block under a bonded punch, per mixed pair.

    python bench/bench_mixed_indentation.py --pairs P2-P0 P2-P1 P2+-P1disc --cells 6 --depth 0.3

Block 10 × 5 × 10 mm of Table 1 distal soft tissue (D1 = D2 = 1e-9 Pa⁻¹, K/μ ≈ 6e5), base
clamped, the central 5 × 5 mm of the top face bonded to a rigid punch pushed down by
``depth`` × 5 mm (displacement ramp, fe_core.nonlinear). The exact solution has J − 1 ≈ p/K ≈
1e-4 everywhere, so |J − 1| at the degree-4 points (the points ``summary.json``'s
``soft_tissue_det_F_range`` uses) is discretisation error: the quantity issue 20 is about.

The pairs run through ``fe_core.hyperelastic`` unchanged (its u–p perturbed-Lagrangian
``mixed_up`` form): P2–P0 as today; P2+–P1disc is ``element_group`` on a scalar
``ElementTetCCR`` basis with ``pressure_order=1`` (the vector DOF convention 3·dof + component
holds for CCR, checked); Taylor–Hood is the P1disc group with its four pressures per element
mapped onto the element's vertices (shared, so the pressure is continuous and global).

Measured 2026-12-18 (load avg 4–5), 30 % indentation (every run converged, no cutbacks):

    pair         tets  unknowns  det F min   max   |J-1| rms  p99   elements with |J-1| > 0.2
    P2-P0         648     4197     0.280    2.756    0.147   0.483    386 (60 %)
    P2-P1         648     3745     0.335    1.797    0.101   0.406    136 (21 %)
    P2+-P1disc    648    12405     0.369    1.496    0.058   0.254     60  (9 %)
    P2-P0        1536     9339     0.359    1.920    0.105   0.379    612 (40 %)
    P2-P1        1536     8208     0.354    2.023    0.105   0.455    280 (18 %)
    P2+-P1disc   1536    28539     0.574    1.287    0.033   0.129     30  (2 %)
    P2-P0        3000    17553     0.252    3.193    0.101   0.366    828 (28 %)
    P2-P1        3000    15279     0.217    2.032    0.067   0.281    230  (8 %)

(15 %: P2-P0 / P2-P1 / P2+-P1disc at 1536 tets: rms 0.053 / 0.045 / 0.015.) Time: P2+-P1disc
151 s and 690 s against P2-P0's 23 s and 46 s (15-point rule, 15-node elements, the pressure
not condensed before the factorisation in this StaticProblem path). The minimum sits at the
punch edge, a true singularity, so it is mesh-dependent for every pair; the RMS, p99 and
the element count are the better measures.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fe_core.materials import MooneyRivlin  # noqa: E402

SOFT = MooneyRivlin(C10_Pa=1704.0, C01_Pa=0.0, C11_Pa=8160.0, D1_per_Pa=1e-9, D2_per_Pa=1e-9,
                    density_kg_m3=2000.0)
L, HEIGHT = 0.01, 0.005


def soft_group(mesh, pair: str):
    """(scalar basis, mixed_up ElementGroup) of ``pair`` on ``mesh``."""
    from skfem import Basis, ElementTetCCR, ElementTetP2
    from fe_core.hyperelastic import element_group
    if pair == "P2-P0":
        b = Basis(mesh, ElementTetP2(), intorder=2)
        return b, element_group(b, SOFT, formulation="mixed_up", pressure_order=0)
    if pair == "P2+-P1disc":
        b = Basis(mesh, ElementTetCCR(), intorder=6)   # exact for the linear stiffness
        return b, element_group(b, SOFT, formulation="mixed_up", pressure_order=1)
    if pair == "P2-P1":
        b = Basis(mesh, ElementTetP2(), intorder=2)
        g = element_group(b, SOFT, formulation="mixed_up", pressure_order=1)
        # ψ_k are the barycentric coordinates of vertex k: share p_k between the elements
        # meeting at that vertex (one scale for all, so a shared unknown means one pressure)
        return b, replace(g, pressure_dofs=3 * b.N + mesh.t.T,
                          pressure_scale=np.full(len(g.dofs), g.pressure_scale.mean()))
    raise ValueError(pair)


def run(pair: str, cells: int, depth: float, stations=(0.5, 1.0)):
    from skfem import Basis, MeshTet
    from fe_core.constitutive import det3
    from fe_core.hyperelastic import deformation_gradient, element_group, n_unknowns
    from fe_core.nonlinear import NewtonOptions, solve_load_path
    from fe_core.static_problem import StaticProblem, constraint_map
    m = MeshTet.init_tensor(np.linspace(0, L, cells + 1),
                            np.linspace(0, HEIGHT, cells // 2 + 1), np.linspace(0, L, cells + 1))
    b, grp = soft_group(m, pair)
    n, nu = n_unknowns(b, [grp]), 3 * b.N
    x = b.doflocs
    bot = np.flatnonzero(np.isclose(x[1], 0.0))
    top = np.flatnonzero(np.isclose(x[1], HEIGHT))
    punch = top[(np.abs(x[0, top] - L / 2) <= L / 4 + 1e-12)
                & (np.abs(x[2, top] - L / 2) <= L / 4 + 1e-12)]
    fixed = np.unique(np.concatenate([(3 * bot[:, None] + np.arange(3)).ravel(),
                                      (3 * punch[:, None] + np.arange(3)).ravel()]))

    def g(lf):
        u = np.zeros(n)
        u[3 * punch + 1] = -depth * HEIGHT * lf
        return u
    T, _ = constraint_map(n, fixed)
    prob = StaticProblem([grp], T, g, n_displacement=nu)
    grp4 = element_group(Basis(m, b.elem, intorder=4), SOFT, formulation="displacement")
    rows = []

    def on_step(st):
        if min(abs(st.load_factor - s) for s in stations) > 1e-9:
            return
        J = det3(deformation_gradient(grp4, prob.full(st.u, st.load_factor)[:nu]))
        d = np.abs(J - 1.0)
        rows.append((st.load_factor * depth, J.min(), J.max(), np.sqrt((d ** 2).mean()),
                     np.quantile(d, 0.99), int((d.max(axis=1) > 0.2).sum())))
    t0 = time.perf_counter()
    res = solve_load_path(prob, np.zeros(T.shape[1]), stations=[s for s in stations if s < 1],
                          opts=NewtonOptions(initial_step=0.1, max_step=0.1, min_step=1e-3),
                          on_step=on_step)
    return m.t.shape[1], n, nu, rows, res, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", nargs="+", default=["P2-P0", "P2-P1", "P2+-P1disc"])
    ap.add_argument("--cells", type=int, nargs="+", default=[6])
    ap.add_argument("--depth", type=float, default=0.3, help="punch travel / block height")
    args = ap.parse_args(argv)
    print(f"{'pair':11s} {'tets':>5s} {'unknowns':>8s} {'indent':>6s} {'det F min':>9s} "
          f"{'max':>6s} {'|J-1| rms':>9s} {'p99':>6s} {'elem >0.2':>9s} {'steps':>5s} {'s':>5s}")
    for cells in args.cells:
        for pair in args.pairs:
            E, n, nu, rows, res, t = run(pair, cells, args.depth)
            for r in rows:
                print(f"{pair:11s} {E:5d} {n:8d} {100 * r[0]:5.0f}% {r[1]:+9.3f} {r[2]:6.3f} "
                      f"{r[3]:9.3f} {r[4]:6.3f} {r[5]:9d} {res.n_steps:5d} {t:5.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
