"""``fingervib run`` end to end on the coarse preset, and ``python build_fmu.py`` on a fresh
cache, with one grip level (``--config``): the first computes the 30 N ROM from the shipped
preload state (issue 22 item 5), the run reuses it and adds the sweep, the FMUs and the
co-simulation check (issue 21 asks for a CLI test of ``run``). Both share one cache, in one
module, so the ROM fit (~1–2 min here) is paid once."""
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fingervib.cli import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def one_level(tmp_path_factory):
    root = tmp_path_factory.mktemp("run_cli")
    conf = root / "one_level.toml"
    conf.write_text("[grip]\nlevels_N = [30.0]\n")
    return conf, root / "cache"


@pytest.mark.slow
def test_root_build_fmu_computes_the_roms_it_needs(one_level, tmp_path):
    from fmpy.validation import validate_fmu
    conf, cache = one_level
    env = dict(os.environ, FINGERVIB_CACHE=str(cache), PYTHONPATH=str(ROOT),
               OPENBLAS_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(ROOT / "build_fmu.py"), "--preset", "coarse",
                        "--config", str(conf), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, env=env, timeout=3600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "computing (or reusing) the coarse ROM stack at 30 N" in r.stderr
    built = sorted(p.name for p in (tmp_path / "out").glob("*.fmu"))
    # with gcc: the native FMU and the rig (PalmArm, Shaker, ShakerDrive FMUs, FingerRig.ssp)
    rig = ["FingerFE_native.fmu", "PalmArm.fmu", "Shaker.fmu", "ShakerDrive.fmu"]
    want = ["FingerFE.fmu"] + (rig if shutil.which("gcc") else [])
    assert built == sorted(want), (built, r.stdout)
    for name in built:
        assert validate_fmu(str(tmp_path / "out" / name)) == []
    assert (tmp_path / "out" / "FingerRig.ssp").is_file() == bool(shutil.which("gcc"))


@pytest.mark.slow
def test_run_end_to_end_on_the_coarse_preset(one_level, tmp_path):
    conf, cache = one_level
    out = tmp_path / "out"
    assert main(["run", "--preset", "coarse", "--config", str(conf), "--out", str(out),
                 "--cache-dir", str(cache), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    level = s["grip_levels"]["30"]
    assert abs(level["grip_force_N"] / 30.0 - 1) <= 0.005          # the root search's tolerance
    for seg in ("distal", "middle", "proximal"):
        assert 20.0 < level["segments"][seg]["resonance_Hz"] < 1000.0
    assert level["sweep_solver"]["validation"]["max_error_pct_of_peak_vs_direct"] <= 0.15
    rom = s["rom"]["30"]
    assert rom["n_states"] > 0 and rom["error_pct_of_peak"]["10_1000Hz"] <= 1.0   # its target
    check = s["cosim"]["30"]
    assert check["converged"]
    # the run's own criterion: the FMU co-simulation within 2 % of the direct solve where
    # |T| ≥ 2 % of the curve's peak, now also at each segment's resonance
    assert all(v <= 0.02 for v in check["max_rel_error_where_T_ge_2pct_of_peak"].values())
    f_chk = check["freqs_Hz"]
    assert len(f_chk) >= 6
    assert s["fmu"] == "FingerFE.fmu" and (out / "FingerFE.fmu").is_file()
    # summary.json is the manifest: every file it lists is there with that hash
    for name, info in s["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == info["sha256"], name
    for name in ("transmissibility_30N.csv", "cosim_vs_direct.png", "bode_assembled.png"):
        assert name in s["files"]
    # a rerun with nothing changed is served from the cache and gives the same numbers
    assert main(["run", "--preset", "coarse", "--config", str(conf), "--out", str(out),
                 "--cache-dir", str(cache), "--quiet"]) == 0
    s2 = json.loads((out / "summary.json").read_text())
    assert s2["grip_levels"] == s["grip_levels"] and s2["rom"] == s["rom"]
    assert s2["cosim"]["30"]["T_cosim"] == check["T_cosim"]
