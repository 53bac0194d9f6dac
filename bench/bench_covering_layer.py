"""Benchmark: how wrong the covering's Winkler law is under a preloaded finger (issue 20 item 2).

    python bench/bench_covering_layer.py --preset coarse --grips 30 50 [--h-mm 1.0 0.7]
    python bench/bench_covering_layer.py --preset coarse --grips 30 --effect

Part 1 (``fe_core.covering_layer``): the contact forces of the shipped preload state (each
contact node's normal and friction force, spread over the outer face by a cosine bump of twice
its tributary disc's radius; ``--load interpolate``: its pressure t_N/A and friction f_T/A
interpolated linearly over the surface (θ, z), a cross-check; either rescaled to the nodes'
Σ t_N, the factor printed) are applied to the
1.5 mm covering as a bonded, nearly incompressible continuum (Table 1: μ_c = 2 (C10 + C01),
K = 2/D1), meshed as a sector of the cylinder with the contact patch and a margin of 6
thicknesses. Printed per segment: the compression under the contact nodes from the continuum
(w) and from the Winkler law the preload uses (h_W = p t / 3μ_c), their force-weighted ratio
Σ t_N w / Σ t_N h_W, the deepest of each, and the equivalent uniform Winkler modulus factor
3 · Σ t_N h_W / Σ t_N w (the model's ``CoveringSpringParams.normal_modulus_factor`` is 3).

Part 2 (``--effect``): resonance and peak T per segment from the reduced-basis sweep of the
model linearised with (a) the Winkler springs on the shipped state (today's default), (b) the
Winkler springs with the factor raised to the measured equivalent, on the preload re-solved
by continuation to it (same grip target; a uniform factor is only a proxy of the layer), (c)
the bonded layer itself in the dynamic model (``linearise(covering="bonded_layer")``) on the
shipped state, (d) the layer on the state of (b); and the moment scale, strain and Winkler
compression of the two static states.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SEGMENTS = ("distal", "middle", "proximal")


def contact_tractions(mesh, state):
    """Deformed positions (k, 3), reference areas (k,), normal forces (k,), friction forces
    (k, 3) and segment index (k,) of the state's contact candidates."""
    from skfem import Basis, ElementTetP2
    from fe_core.model import skfem_mesh
    from fe_core.preload import skin_p2
    from fe_core.preload.problem import p2_node_segment
    basis = Basis(skfem_mesh(mesh), ElementTetP2(), intorder=0)
    skin = skin_p2(mesh, basis)
    ids = np.asarray(state.contact_node_ids, dtype=int)
    x = skin.points_m[ids] + np.asarray(state.displacement_m).reshape(-1, 3)[ids]
    return (x, skin.areas_m2[ids], np.asarray(state.contact_normal_force_N, float),
            np.asarray(state.contact_tangential_force_N, float), p2_node_segment(mesh, basis)[ids])


def layer_compression(mesh, state, mu, bulk, h_m, n_through, load="kernel"):
    from scipy.interpolate import LinearNDInterpolator
    from fe_core.covering_layer import (bump_radius_m, cosine_bump, layer_displacement,
                                        layer_faces, sector_around)
    x, A, tN, fT, seg = contact_tractions(mesh, state)
    R_h, t = mesh.handle_radius_m, mesh.covering_thickness_m
    R = R_h + t
    th = np.arctan2(x[:, 1], x[:, 0])
    on = tN > 0
    ts = np.column_stack([th * R, x[:, 2]])            # arc length and z on the outer face
    lm = sector_around(th, x[:, 2], R_h, t, 6 * t, h_m, n_through)
    normal = np.column_stack([np.cos(th), np.sin(th), np.zeros_like(th)])
    force = -(tN[:, None] * normal + fT)[on]           # the finger's push on the covering (N)
    if load == "kernel":
        # each node's force spread by the cosine bump of bonded_layer_stiffness on the outer
        # face: exact resultant, smooth at the layer's scale
        rho = bump_radius_m(A[on])
        norm = np.pi * rho ** 2 * (0.5 - 2.0 / np.pi ** 2)      # ∫ cosine_bump dA
        centres = ts[on]

        def field(q):                                  # q (n, 2) → (n, 3) traction (Pa)
            out = np.zeros((len(q), 3))
            for lo in range(0, len(q), 4096):
                d = np.linalg.norm(q[lo:lo + 4096, None, :] - centres[None], axis=2)
                out[lo:lo + 4096] = (cosine_bump(d, rho) / norm) @ force
            return out
    elif load == "interpolate":
        # nodal pressure t_N/A and friction f_T/A interpolated linearly over (s, z)
        interp = LinearNDInterpolator(ts, np.column_stack([tN / A, fT / A[:, None]]),
                                      fill_value=0.0)

        def field(q):
            v = interp(q)
            th_q = q[:, 0] / R
            n = np.column_stack([np.cos(th_q), np.sin(th_q), np.zeros_like(th_q)])
            return -(v[:, :1] * n) - v[:, 1:]
    else:
        raise ValueError(f"load must be 'kernel' or 'interpolate', got {load!r}")

    def traction(X):
        shp = X.shape[1:]
        P = X.reshape(3, -1)
        q = np.column_stack([np.arctan2(P[1], P[0]) * R, P[2]])
        return field(q).T.reshape((3,) + shp)

    # the applied pressure's resultant (quadrature) against the nodes' Σ t_N (rescaled to it)
    from skfem import ElementTetP1, FacetBasis, Functional
    bonded, on_top = layer_faces(R_h, t, n_through)
    top = lm.facets_satisfying(on_top, boundaries_only=True)
    fb = FacetBasis(lm, ElementTetP1(), facets=top, intorder=6)
    total = Functional(lambda w: -(traction(w.x) * w.n).sum(axis=0)).assemble(fb)
    ratio = total / tN[on].sum()
    # just inside the faceted outer face (a chord lies h²/8R below the cylinder), < 1 % of t
    r_probe = R - 2.0 * (h_m * h_m / (8.0 * R))
    probe = np.column_stack([r_probe * np.cos(th[on]), r_probe * np.sin(th[on]), x[on, 2]])
    t0 = time.perf_counter()
    u = layer_displacement(
        lm, mu, bulk, traction=lambda X: traction(X) / ratio,
        bonded=bonded, loaded=on_top, probe_points_m=probe)
    solve_s = time.perf_counter() - t0
    n_out = np.column_stack([np.cos(th[on]), np.sin(th[on]), np.zeros(on.sum())])
    w = -(u * n_out).sum(axis=1)
    hW = tN[on] / A[on] * t / (3.0 * mu)
    return {"w": w, "hW": hW, "tN": tN[on], "seg": seg[on], "resultant_ratio": ratio,
            "n_tets": lm.t.shape[1], "solve_s": solve_s}


def print_part1(preset, grip, r, h_mm, n_through, load):
    print(f"\n{preset} {grip:g} N, load {load}, layer h = {h_mm} mm × {n_through} through t, "
          f"{r['n_tets']} tets, solve {r['solve_s']:.1f} s; interpolated resultant / Σ t_N = "
          f"{r['resultant_ratio']:.4f} (rescaled)")
    print(f"{'segment':9s} {'nodes':>5s} {'Σ t_N w / Σ t_N h_W':>20s} {'max w mm':>9s} "
          f"{'max h_W mm':>10s} {'equiv. factor':>13s}")
    rows = [(s, r["seg"] == i) for i, s in enumerate(SEGMENTS)] + [("all", r["seg"] >= 0)]
    for name, m in rows:
        if not m.any():
            continue
        q = (r["tN"][m] * r["w"][m]).sum() / (r["tN"][m] * r["hW"][m]).sum()
        print(f"{name:9s} {m.sum():5d} {q:20.3f} {1e3 * r['w'][m].max():9.4f} "
              f"{1e3 * r['hW'][m].max():10.4f} {3.0 / q:13.1f}")
    return 3.0 * (r["tN"] * r["hW"]).sum() / (r["tN"] * r["w"]).sum()


def effect(cfg, mesh, preset, grip, cache, factor):
    """Resonances, peak T, moment scale, strain of the dynamic model with (a) the Winkler
    springs on the shipped state, (b) the Winkler springs with ``factor`` on the state continued
    to it, (c) the bonded layer on the shipped state, (d) the bonded layer on the state of (b)."""
    from fe_core.harmonic import resonance_and_peak, transmissibility
    from fe_core.linearise import linearise
    from fe_core.preload import continue_preload
    from fingervib.stages import preload as st_preload
    from fingervib.stages.mesh import fe_params
    from fingervib.stages.preload_inputs import preload_setup
    from fingervib.stages.sweep import frequency_grid, reduced_basis_sweep
    materials, palm, joints, contact = fe_params(cfg)
    state0 = st_preload.preload_stage(cfg, mesh, preset, grip, cache)
    t0 = time.perf_counter()

    def setup_at(lam):
        return preload_setup(cfg, mesh, dataclasses.replace(
            contact, normal_modulus_factor=3.0 + lam * (factor - 3.0)))
    state_f = continue_preload(setup_at, state0, grip)
    t_cont = time.perf_counter() - t0
    freqs = frequency_grid(cfg)
    e = np.asarray(cfg.excitation.direction, complex)
    cases = {"Winkler ×3": (state0, contact, "winkler"),
             f"Winkler ×{factor:.1f}": (state_f, dataclasses.replace(
                 contact, normal_modulus_factor=factor), "winkler"),
             "layer, ×3 state": (state0, contact, "bonded_layer"),
             f"layer, ×{factor:.1f} state": (state_f, contact, "bonded_layer")}
    out = {}
    for name, (state, c, cov) in cases.items():
        t1 = time.perf_counter()
        model = linearise(state, mesh, materials, palm, joints, c, covering=cov)
        t_lin = time.perf_counter() - t1
        fr, _, _ = reduced_basis_sweep(model, freqs, cfg)
        out[name] = (state, {s: resonance_and_peak(freqs, transmissibility(fr.point(s), e))
                             for s in SEGMENTS}, t_lin, time.perf_counter() - t1 - t_lin)
    names = list(cases)
    print(f"\n{preset} {grip:g} N: the covering in the dynamic model (static state: Winkler "
          f"×3 shipped, or continued to ×{factor:.1f} at the same grip target in "
          f"{t_cont:.0f} s); change against Winkler ×3")
    print(f"{'':22s}" + "".join(f"{n:>22s}" for n in names))
    ref = out[names[0]]
    for s in SEGMENTS:
        for k, what in ((0, "resonance Hz"), (1, "peak T")):
            row = f"{s + ' ' + what:22s}"
            for n in names:
                v = out[n][1][s][k]
                row += f"{v:12.3f} ({100 * (v / ref[1][s][k] - 1):+6.1f} %)"
            print(row)
    for what, get in (("grip N", lambda st: st.grip_force_N),
                      ("moment scale N·m", lambda st: st.moment_scale_Nm),
                      ("max comp. log strain", lambda st: st.max_compressive_log_strain),
                      ("Winkler compr. mm", lambda st: 1e3 * st.max_penetration_m)):
        row = f"{what:22s}"
        for n in names:
            v = get(out[n][0])
            row += f"{v:12.4f} ({100 * (v / get(ref[0]) - 1):+6.1f} %)"
        print(row)
    print("linearise / sweep s: " + ", ".join(f"{n} {out[n][2]:.0f} / {out[n][3]:.0f}"
                                               for n in names))


def main(argv=None) -> int:
    from fingervib.cache import StageCache
    from fingervib.config import config_from_dict
    from fingervib.stages import mesh as st_mesh
    from fingervib.stages import preload as st_preload
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="coarse", choices=["coarse", "default"])
    ap.add_argument("--grips", type=float, nargs="+", default=[30.0, 50.0],
                    help="shipped levels: 15, 30, 50 N")
    ap.add_argument("--h-mm", type=float, nargs="+", default=[1.0],
                    help="in-plane element sizes of the layer (a convergence check with two)")
    ap.add_argument("--through", type=int, default=3, help="P2 elements through the thickness")
    ap.add_argument("--load", default="kernel", choices=["kernel", "interpolate"],
                    help="how the nodes' forces become a traction on the covering (docstring)")
    ap.add_argument("--effect", action="store_true",
                    help="also re-solve with the equivalent Winkler factor (part 2)")
    ap.add_argument("--cache", default=".cache/bench_covering_layer")
    args = ap.parse_args(argv)
    cfg = config_from_dict({"grip": {"preload": True}})
    cache = StageCache(Path(args.cache))
    mesh = st_mesh.mesh_stage(cfg, args.preset, Path(args.cache))
    cov = cfg.materials.covering
    mu, bulk = 2.0 * (cov.C10_Pa + cov.C01_Pa), 2.0 / cov.D1_per_Pa
    print(f"covering μ_c = {mu:.0f} Pa, K = {bulk:.3g} Pa, t = "
          f"{1e3 * mesh.covering_thickness_m} mm; load average {os.getloadavg()[0]:.2f}")
    for g in args.grips:
        state = st_preload.preload_stage(cfg, mesh, args.preset, g, cache)
        factor = None
        for h in args.h_mm:
            r = layer_compression(mesh, state, mu, bulk, h * 1e-3, args.through, args.load)
            factor = print_part1(args.preset, g, r, h, args.through, args.load)
        if args.effect:
            effect(cfg, mesh, args.preset, g, cache, factor)
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
