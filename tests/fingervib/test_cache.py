import numpy as np
import pytest

from fingervib.cache import StageCache, stage_key


def test_round_trip_and_key_sensitivity(tmp_path):
    c = StageCache(tmp_path)  # "toy": a stage without a schema (SCHEMAS)
    k1, k2 = stage_key("toy", {"grip": 15.0}), stage_key("toy", {"grip": 30.0})
    assert k1 != k2 and k1 == stage_key("toy", {"grip": 15.0})
    c.store("toy", k1, {"T": np.arange(3.0)}, {"grip_N": 15.0})
    arrays, meta = c.load("toy", k1)
    np.testing.assert_array_equal(arrays["T"], np.arange(3.0))
    assert meta["grip_N"] == 15.0
    assert c.load("toy", k2) is None


def test_corrupt_entry_is_named_and_others_survive(tmp_path, capsys):
    c = StageCache(tmp_path)
    ka, kb = stage_key("s", 1), stage_key("s", 2)
    c.store("s", ka, {"x": np.ones(2)}, {})
    c.store("s", kb, {"x": np.zeros(2)}, {})
    npz, _ = c.paths("s", ka)
    npz.write_bytes(b"not a zip file")
    assert c.load("s", ka) is None  # recomputed (issue 24: as a corrupt mesh is)
    assert npz.name in capsys.readouterr().err
    np.testing.assert_array_equal(c.load("s", kb)[0]["x"], np.zeros(2))


@pytest.mark.parametrize("drop", ["freqs_Hz", "output_names"])
def test_an_entry_lacking_a_field_is_recomputed_with_the_file_named(tmp_path, capsys, drop):
    c = StageCache(tmp_path)
    k = stage_key("sweep", 1)
    arrays = {"freqs_Hz": np.ones(2), "Y": np.ones(2), "nodal_fields": np.ones(2)}
    meta = dict.fromkeys(("output_names", "n_dof", "n_nodes", "n_tets", "element_order",
                          "backend", "n_freq", "factor_s_mean"), 1)
    arrays.pop(drop, None)
    meta.pop(drop, None)
    c.store("sweep", k, arrays, meta)
    assert c.load("sweep", k) is None
    err = capsys.readouterr().err
    assert drop in err and c.paths("sweep", k)[0].name in err


_KILLED_RUN = '''
import subprocess, sys, tempfile, time
from pathlib import Path
from fingervib.cache import run_temp_dir
with run_temp_dir(Path(sys.argv[1])) as d:
    Path(tempfile.mkdtemp(prefix="fingerfe_stage_"), "FingerFE.fmu").write_bytes(b"x")
    subprocess.run(["sh", "-c", 'echo asm > "$TMPDIR/ccXXXXXX.s"'], check=True)  # as gcc
    print("ready", flush=True)
    time.sleep(60)
'''


def test_a_killed_runs_temporaries_stay_in_the_cache_and_the_next_run_removes_them(tmp_path):
    """A process in ``run_temp_dir`` (what every cache-using verb runs in) writes a tempfile
    folder and has a child write into ``$TMPDIR``, then is killed by SIGKILL: nothing in the
    system temp directory (its own here), both files under ``<cache>/tmp``; the next
    ``run_temp_dir`` on this host removes that folder and keeps those of live processes and
    of other hosts."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from fingervib.cache import run_temp_dir
    root = Path(__file__).resolve().parents[2]
    system_tmp, cache = tmp_path / "system_tmp", tmp_path / "cache"
    system_tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(system_tmp), "PYTHONPATH": str(root)}
    p = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(cache)], env=env,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    assert list(system_tmp.iterdir()) == []
    (dead,) = (cache / "tmp").iterdir()
    assert sorted(f.name for f in dead.rglob("*") if f.is_file()) == ["FingerFE.fmu",
                                                                       "ccXXXXXX.s"]
    host = socket.gethostname()
    live, other = cache / "tmp" / f"{host}-1-00000000", cache / "tmp" / "elsewhere-2-00000000"
    live.mkdir()
    other.mkdir()
    before = tempfile.gettempdir()
    with run_temp_dir(cache) as d:
        assert tempfile.gettempdir() == os.environ["TMPDIR"] == str(d)
        assert sorted(x.name for x in (cache / "tmp").iterdir()) == sorted(
            [d.name, live.name, other.name])
    assert tempfile.gettempdir() == before and not d.exists()


def test_a_script_without_a_main_guard_fails_instead_of_hanging(tmp_path):
    """A spawned worker re-runs an unguarded script's top level and asks for the mesh lock
    its parent holds: both processes hung for good (a futex wait, measured 10 min); now the
    worker says what to do and the parent fails, within the timeout."""
    import subprocess
    import sys
    script = tmp_path / "unguarded.py"
    script.write_text("from fingervib.config import config_from_dict\n"
                      "from fingervib.stages import mesh as st_mesh\n"
                      f"st_mesh.mesh_stage(config_from_dict({{}}), 'coarse', {str(tmp_path / 'c')!r})\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=180, cwd=tmp_path)
    assert r.returncode != 0
    assert "if __name__ == \"__main__\":" in r.stderr and "its parent holds" in r.stderr
