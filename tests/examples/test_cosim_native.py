"""examples/cosim_native_fmu.py runs on the coarse preset; its co-simulated |T| at 100 Hz equals
the direct monolithic FE solve within the ROM's stated error (ROM 0.14 % of peak on this ROM,
the 50 µs coupling step ~0.1 % of peak at 1 kHz and less at 100 Hz; bound 1 % as the Bode
example's)."""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fe_core.harmonic import solve_harmonic
from fingervib import pipeline
from fingervib.config import load_config

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
def test_native_cosim_example_matches_direct(tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "fingervib-system-cache"  # shared with the Bode example
    out = tmp_path_factory.mktemp("example_native")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "cosim_native_fmu.py"),
                        "--preset", "coarse", "--grip", "30", "--cache-dir", str(cache),
                        "--out", str(out)], capture_output=True, text=True, env=env, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    value = float(re.search(r"distal_T_yy_100Hz_cosim=([0-9.eE+-]+)", r.stdout).group(1))
    assert (out / "FingerFE_native.fmu").exists()
    cfg = load_config()
    mesh = pipeline.mesh_stage(cfg, "coarse", cache)
    mono = pipeline.linear_model_stage(cfg, mesh, "coarse")
    fr = solve_harmonic(mono, [100.0], progress=False)
    j = fr.output_names.index("distal_y")
    ref = abs(fr.Y[0, j, 1])
    peak = np.abs(solve_harmonic(mono, np.geomspace(20, 500, 8), progress=False).Y[:, j, 1]).max()
    assert abs(value - ref) <= 0.01 * max(peak, ref), (value, ref, peak)
