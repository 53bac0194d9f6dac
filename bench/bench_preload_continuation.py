"""Benchmark: a preload re-solved by continuation against a fresh ramp (issue 20 item 4).

    OPENBLAS_NUM_THREADS=1 python bench/bench_preload_continuation.py --preset coarse
    python bench/bench_preload_continuation.py --preset default --grip 30

Starts from the shipped state of the embedded default configuration at ``--grip`` and asks for
the same grip with the soft tissues ``--stiffness`` times stiffer (C10, C01, C11 scaled, D1 and
D2 divided: every modulus) and the DIP:PIP:MCP moment ratio's DIP and PIP shares changed by
``--ratio-change`` (relative), by ``fe_core.preload.continue_preload``, then by a fresh ramp
from rest with the same parameters. Prints wall time, Newton iterations and steps of each, and
the continued state's grip, peak compressive log strain per segment and peak contact pressure
per segment relative to the fresh ramp's. The load average is printed (the machine is shared).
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


def scaled_materials(materials: dict, factor: float) -> dict:
    """Every soft tissue's moduli × ``factor`` (the compliances D1, D2 ÷ ``factor``)."""
    out = dict(materials)
    for name, m in materials.items():
        if name.startswith("soft_"):
            out[name] = dataclasses.replace(
                m, C10_Pa=m.C10_Pa * factor, C01_Pa=m.C01_Pa * factor, C11_Pa=m.C11_Pa * factor,
                D1_per_Pa=m.D1_per_Pa / factor, D2_per_Pa=m.D2_per_Pa / factor)
    return out


def main(argv=None) -> int:
    from fe_core.preload import build_preload, preload_to_grips
    from fe_core.preload import continue_preload
    from fingervib.cache import StageCache
    from fingervib.config import config_from_dict
    from fingervib.stages import mesh as st_mesh
    from fingervib.stages import preload as st_preload
    from fingervib.stages.mesh import fe_params

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="coarse", choices=["coarse", "default"])
    ap.add_argument("--grip", type=float, default=30.0, help="a shipped level: 15, 30 or 50 N")
    ap.add_argument("--stiffness", type=float, default=1.3)
    ap.add_argument("--ratio-change", type=float, default=0.1)
    ap.add_argument("--increments", type=int, default=2)
    ap.add_argument("--no-fresh", action="store_true", help="skip the fresh ramp")
    ap.add_argument("--cache", default=".cache/bench_preload_continuation")
    args = ap.parse_args(argv)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(relativeCreated)8.0f ms %(message)s")

    cfg = config_from_dict({"grip": {"preload": True}})
    cache = StageCache(Path(args.cache))
    mesh = st_mesh.mesh_stage(cfg, args.preset, Path(args.cache))
    state0 = st_preload.preload_stage(cfg, mesh, args.preset, args.grip, cache)
    materials, palm, joints, contact = fe_params(cfg)
    base = st_preload.preload_setup(cfg, mesh).params
    r0 = np.asarray(cfg.grip.moment_ratio_dip_pip_mcp, float)
    r1 = r0 * np.array([1 + args.ratio_change, 1 + args.ratio_change, 1.0])

    def setup_at(lam: float):
        params = dataclasses.replace(base, moment_ratio=tuple(r0 + lam * (r1 - r0)))
        return build_preload(mesh, scaled_materials(materials, 1 + lam * (args.stiffness - 1)),
                             palm, joints, contact, params)

    t0 = time.perf_counter()
    cont = continue_preload(setup_at, state0, args.grip, increments=args.increments)
    t_cont = time.perf_counter() - t0
    rows = [("continued", cont, t_cont)]
    if not args.no_fresh:
        t0 = time.perf_counter()
        fresh = preload_to_grips(setup_at(1.0), [args.grip])[0]
        rows.append(("fresh ramp", fresh, time.perf_counter() - t0))
    print(f"\n{args.preset}, {args.grip:g} N, soft tissue ×{args.stiffness:g}, moment ratio "
          f"{tuple(float(x) for x in r0)} → {tuple(round(float(x), 4) for x in r1)}")
    print(" what        grip_N   LE_max d/m/p            p_max d/m/p kPa        Newton steps  wall_s")
    for name, st, t in rows:
        print(f" {name:10s} {st.grip_force_N:7.3f}  "
              + "/".join(f"{x:.4f}" for x in st.max_compressive_log_strain_per_segment)
              + "   " + "/".join(f"{x / 1e3:.1f}" for x in st.max_contact_pressure_Pa)
              + f"   {st.newton_iterations:6d} {st.n_steps:5d} {t:7.1f}")
    if len(rows) == 2:
        c, f = cont, rows[1][1]
        d_le = np.abs(np.array(c.max_compressive_log_strain_per_segment)
                      / np.array(f.max_compressive_log_strain_per_segment) - 1)
        d_p = np.abs(np.array(c.max_contact_pressure_Pa) / np.array(f.max_contact_pressure_Pa)
                     - 1)
        print(f" continued vs fresh: grip {c.grip_force_N / f.grip_force_N - 1:+.3%}, strain "
              + "/".join(f"{x:.2%}" for x in d_le) + ", pressure "
              + "/".join(f"{x:.2%}" for x in d_p) + f"; {rows[1][2] / t_cont:.1f}× faster")
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
