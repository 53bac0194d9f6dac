"""Benchmark: what re-checking a cached preload state costs on every use (issue 20 item 5).

    python bench/bench_preload_check.py --preset default --grip 30

Serves the shipped state of the embedded default configuration into a private cache (its first
check), then times a later run's check of the cached copy (``fingervib.stages.preload.
checked_cached_preload``: the setup's assembly and one residual) and a repeated use in the same
process (no new check). Prints the seconds and the check's record (``preload_source``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from fingervib.cache import StageCache
    from fingervib.config import config_from_dict
    from fingervib.stages import mesh as st_mesh
    from fingervib.stages import preload as st_preload

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="coarse", choices=["coarse", "default"])
    ap.add_argument("--grip", type=float, default=30.0, help="a shipped level: 15, 30 or 50 N")
    ap.add_argument("--cache", default=".cache/bench_preload_check")
    args = ap.parse_args(argv)
    cfg = config_from_dict({"grip": {"preload": True}})
    cache = StageCache(Path(args.cache))
    mesh = st_mesh.mesh_stage(cfg, args.preset, Path(args.cache))
    path = st_preload.preload_path(cfg, mesh, args.preset, args.grip, cache)
    path.unlink(missing_ok=True)
    times = {}
    for what in ("served (first check)", "later run (re-check)", "same process (no check)"):
        if what.startswith("later"):
            st_preload.forget_checks()
        t0 = time.perf_counter()
        st_preload.preload_stage(cfg, mesh, args.preset, args.grip, cache)
        times[what] = time.perf_counter() - t0
    for what, s in times.items():
        print(f"{args.preset} {args.grip:g} N  {what:26s} {s:7.3f} s")
    print(json.dumps(st_preload.preload_source(cfg, mesh, args.preset, args.grip, cache)["check"]))
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
