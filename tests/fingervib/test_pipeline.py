"""End to end through the CLI on the coarse preset: files, contracts, cache."""
import json
import time
from pathlib import Path

import numpy as np
import pytest

from fingervib.cli import main
from fingervib.outputs.csv import read_transmissibility_csv


@pytest.fixture(scope="module")
def linear_config(tmp_path_factory):
    """The undeformed-pose model (no preload): the fast path through the same pipeline."""
    p = tmp_path_factory.mktemp("cfg") / "linear.toml"
    p.write_text("[grip]\npreload = false\n")
    return p


@pytest.fixture(scope="module")
def sweep_out(tmp_path_factory, linear_config):
    root = tmp_path_factory.mktemp("sweep")
    out, cache = root / "out", root / "cache"
    t0 = time.perf_counter()
    code = main(["sweep", "--preset", "coarse", "--grip", "30", "--n-freq", "16",
                 "--config", str(linear_config), "--out", str(out), "--cache-dir", str(cache)])
    return code, out, cache, time.perf_counter() - t0


def test_reduced_basis_sweep_matches_the_direct_sweep(sweep_out, tmp_path):
    """The default sweep (reduced basis, rb_tolerance 5e-4 = 0.05 % of peak) against a direct
    sweep of the same model and grid: within 0.15 % of each curve's peak (the tolerance and the
    estimator's measured 0.7–1.3× of the true error, with margin), and summary.json states what
    it did, including its own check against direct solves."""
    code, out, cache, _ = sweep_out
    assert code == 0
    conf = tmp_path / "direct.toml"
    conf.write_text('[grip]\npreload = false\n[solver]\nmethod = "direct"\n')
    assert main(["sweep", "--preset", "coarse", "--grip", "30", "--n-freq", "16", "--no-vtu",
                 "--config", str(conf), "--out", str(tmp_path / "direct"),
                 "--cache-dir", str(cache)]) == 0
    f_rb, T_rb = read_transmissibility_csv(out / "transmissibility_30N.csv")
    f_d, T_d = read_transmissibility_csv(tmp_path / "direct" / "transmissibility_30N.csv")
    assert np.array_equal(f_rb, f_d)
    for seg in ("distal", "middle", "proximal"):
        assert np.max(np.abs(T_rb[seg] - T_d[seg])) <= 1.5e-3 * np.max(T_d[seg]), seg
    rb = json.loads((out / "summary.json").read_text())["grip_levels"]["30"]["sweep_solver"]
    assert rb["method"] == "reduced_basis" and rb["converged"]
    assert rb["factorisations"] < 16 + 3                 # fewer than the direct sweep's
    assert rb["max_estimated_error_pct_of_peak"] <= 100 * 5e-4
    assert rb["validation"]["max_error_pct_of_peak_vs_direct"] <= 0.15
    d = json.loads((tmp_path / "direct" / "summary.json").read_text())["grip_levels"]["30"]
    assert d["sweep_solver"] == {"method": "direct", "factorisations": 16 + 3}


def test_sweep_writes_the_contract_files(sweep_out):
    code, out, _, _ = sweep_out
    assert code == 0
    header = (out / "transmissibility_30N.csv").read_text().splitlines()[0]
    assert header == "frequency_Hz,T_distal,T_middle,T_proximal"
    f, T = read_transmissibility_csv(out / "transmissibility_30N.csv")
    assert f.size == 16 and f[0] == pytest.approx(10.0, rel=1e-12) and f[-1] == pytest.approx(5000.0, rel=1e-12)
    for seg in ("distal", "middle", "proximal"):
        assert np.all(np.isfinite(T[seg])) and np.all(T[seg] > 0)
    s = json.loads((out / "summary.json").read_text())
    g = s["grip_levels"]["30"]["segments"]
    for seg in ("distal", "middle", "proximal"):
        # a resonance of the finger inside the paper's band of interest, not at a grid end
        assert 20.0 < g[seg]["resonance_Hz"] < 1000.0
        assert g[seg]["peak_T"] >= max(T[seg]) * (1 - 1e-9)
    assert s["mesh"]["element_order"] == 2 and s["mesh"]["dofs"] > 1000
    assert s["solver"]["backend"] in ("pardiso", "superlu")
    assert (out / "transmissibility.png").stat().st_size > 10_000
    assert (out / "modes_30N.vtu").stat().st_size > 10_000


def test_rerun_is_served_from_the_cache(sweep_out, linear_config):
    _, out, cache, first = sweep_out
    t0 = time.perf_counter()
    # another --out: a --no-vtu run into the first one would replace it whole (no VTU)
    assert main(["sweep", "--preset", "coarse", "--grip", "30", "--n-freq", "16", "--no-vtu",
                 "--config", str(linear_config), "--out", str(out.parent / "rerun"),
                 "--cache-dir", str(cache)]) == 0
    assert time.perf_counter() - t0 < first / 3  # no FE solve the second time


def test_vtu_has_modes_and_location_map(sweep_out):
    import meshio
    _, out, _, _ = sweep_out
    m = meshio.read(out / "modes_30N.vtu")
    for seg in ("distal", "middle", "proximal"):
        T = m.point_data[f"T_at_{seg}_resonance"]
        assert np.all(np.isfinite(T)) and T.max() > 0
        assert m.point_data[f"mode_{seg}_real"].shape == (m.points.shape[0], 3)


def test_report_redraws_from_the_csvs(sweep_out, tmp_path):
    _, out, _, _ = sweep_out
    png = out / "transmissibility.png"
    png.unlink()
    assert main(["report", "--out", str(out)]) == 0
    assert png.stat().st_size > 10_000
    # nothing to redraw (the directory does not exist): bad input, exit 2 before anything
    assert main(["report", "--out", str(tmp_path / "empty")]) == 2


def test_unreachable_grip_is_remembered_and_fails_at_once(sweep_out, tmp_path, capsys,
                                                         monkeypatch):
    """A level the flexion ramp could not reach (its grip peaked below) is recorded beside the
    cache entry: the next sweep at that level fails in seconds with the recorded reason (one
    clear line, exit 1) instead of repeating a long ramp; other levels' entries stay."""
    from fingervib.stages import mesh as st_mesh
    from fingervib.stages import preload as st_preload
    from fingervib.cache import StageCache
    from fingervib.config import config_from_dict
    _, _, cache_dir, _ = sweep_out
    cfg = config_from_dict({"grip": {"preload": True}})
    mesh = st_mesh.mesh_stage(cfg, "coarse", cache_dir)          # cached by sweep_out
    path = st_preload.preload_path(cfg, mesh, "coarse", 30.0, StageCache(cache_dir))
    path.parent.mkdir(parents=True, exist_ok=True)
    marker = st_preload.unreachable_path(path)
    marker.write_text(json.dumps({"grip_N": 30.0, "reason": "the grip peaks at 15.9 N"}))
    conf = tmp_path / "preload.toml"
    conf.write_text("[grip]\npreload = true\n")
    before = sorted(p.name for p in cache_dir.rglob("*") if p.is_file())

    def no_ramp(*a, **k):
        raise AssertionError("the flexion ramp was started again")
    import fe_core.preload
    monkeypatch.setattr(fe_core.preload, "preload_to_grips", no_ramp)
    code = main(["sweep", "--preset", "coarse", "--grip", "30", "--quiet", "--config", str(conf),
                 "--out", str(tmp_path / "out"), "--cache-dir", str(cache_dir)])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "GripNotReachedError" in err and "peaks at 15.9 N" in err and "delete it" in err
    assert sorted(p.name for p in cache_dir.rglob("*") if p.is_file()) == before


# ----------------------------------------------------------------------------------------------
# shipped preload states (fingervib/preload_states): served only after the equilibrium check
# ----------------------------------------------------------------------------------------------

@pytest.fixture()
def shipped_15N(sweep_out, tmp_path, monkeypatch):
    """The shipped coarse 15 N state in a private shipped directory, a fresh cache, the mesh
    of sweep_out's cache, and a flexion ramp that must not run unless a test allows it."""
    import shutil

    from fingervib.stages import mesh as st_mesh
    from fingervib.stages import preload as st_preload
    from fingervib.stages import shipped as st_shipped
    from fingervib.cache import StageCache
    from fingervib.config import config_from_dict
    cfg = config_from_dict({"grip": {"preload": True}})
    mesh = st_mesh.mesh_stage(cfg, "coarse", sweep_out[2])
    cache = StageCache(tmp_path / "cache")
    path = st_preload.preload_path(cfg, mesh, "coarse", 15.0, cache)
    real = st_shipped.shipped_preload_path("coarse", path)
    assert real.exists(), f"no shipped coarse 15 N state {real.name} for the default config"
    shipped = tmp_path / "shipped"
    (shipped / "coarse").mkdir(parents=True)
    shutil.copyfile(real, shipped / "coarse" / real.name)
    monkeypatch.setattr(st_shipped, "SHIPPED_PRELOAD_DIR", shipped)

    class RampStarted(Exception):
        pass

    def no_ramp(*a, **k):
        raise RampStarted("the flexion ramp was started")
    import fe_core.preload
    monkeypatch.setattr(fe_core.preload, "preload_to_grips", no_ramp)
    return cfg, mesh, cache, path, shipped / "coarse" / real.name, RampStarted


def test_shipped_state_is_served_after_its_equilibrium_check(shipped_15N):
    from fingervib.stages import preload as st_preload
    cfg, mesh, cache, path, src, _ = shipped_15N
    state = st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    assert path.read_bytes() == src.read_bytes()          # the cache holds the shipped file
    assert abs(state.grip_force_N / 15.0 - 1.0) <= 0.005
    source = st_preload.preload_source(cfg, mesh, "coarse", 15.0, cache)
    assert source["source"] == "shipped" and source["file"] == src.name
    assert source["residual_N"] <= source["tolerance_N"]


def test_a_shipped_level_is_served_alone(shipped_15N):
    """When the requested level ships, the other levels of ``also`` (which only a ramp
    would use) are not served: each costs an equilibrium check (``fingervib sweep --grip 30``
    checked all three)."""
    import shutil
    from fingervib.stages import preload as st_preload
    from fingervib.stages import shipped as st_shipped
    cfg, mesh, cache, path, src, _ = shipped_15N
    other = st_preload.preload_path(cfg, mesh, "coarse", 30.0, cache)
    real = Path(st_shipped.__file__).resolve().parent.parent / "preload_states" / "coarse" / other.name
    assert real.exists(), f"no shipped coarse 30 N state {real.name} for the default config"
    shutil.copyfile(real, src.parent / real.name)            # 30 N ships too
    assert st_shipped.shipped_preload_path("coarse", other).exists()
    st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache, also=(15.0, 30.0))
    assert path.exists() and not other.exists()


def test_cached_state_is_rechecked_on_every_use(shipped_15N):
    """A later run (here: a fresh process's memory of checks, ``forget_checks``) re-checks the
    cached copy with one residual and records when and with what residual."""
    from fingervib.stages import preload as st_preload
    cfg, mesh, cache, path, src, _ = shipped_15N
    st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    first = st_preload.preload_source(cfg, mesh, "coarse", 15.0, cache)["check"]
    st_preload.forget_checks()
    time.sleep(1.1)                                        # the check's time stamp is in s
    state = st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    check = st_preload.preload_source(cfg, mesh, "coarse", 15.0, cache)["check"]
    assert check["at"] > first["at"]                       # checked again, not copied
    assert check["residual_N"] <= check["accepted_N"]
    # the same state, the same residual (to round-off of the assembly: 1e-9 relative)
    assert check["residual_N"] == pytest.approx(first["residual_N"], rel=1e-9, abs=1e-12)
    assert abs(state.grip_force_N / 15.0 - 1.0) <= 0.005


def test_cached_state_is_refused_after_the_material_law_changes(shipped_15N, monkeypatch,
                                                                 capsys):
    """A code change under the same cache key (here: the soft tissue's long-term C10 2 %
    stiffer, as an edited material law would give) makes the cached shipped copy a non-
    equilibrium: it is refused and kept aside, the shipped file fails the same check, and the
    ramp is started."""
    import dataclasses

    import fe_core.preload.problem as problem
    from fingervib.stages import preload as st_preload
    cfg, mesh, cache, path, src, RampStarted = shipped_15N
    st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)     # served, checked, cached
    assert path.exists()
    st_preload.forget_checks()                                     # the next run
    law = problem.long_term_material
    monkeypatch.setattr(problem, "long_term_material",
                        lambda m: dataclasses.replace(law(m), C10_Pa=1.02 * law(m).C10_Pa))
    with pytest.raises(RampStarted):
        st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    err = capsys.readouterr().err
    assert "the cached state is not an equilibrium of the installed code" in err
    assert "shipped state" in err and "not an equilibrium of the current code" in err
    assert not path.exists() and st_preload.refused_path(path).exists()


def test_shipped_state_failing_the_check_is_not_served(shipped_15N, capsys):
    """A shipped file that is not an equilibrium of the current code (here: its unknowns
    perturbed by 1 %) is reported with its residual and the ramp runs instead."""
    import dataclasses

    from fe_core.preload import PreloadState
    from fingervib.stages import preload as st_preload
    cfg, mesh, cache, path, src, RampStarted = shipped_15N
    st = PreloadState.load(src)
    dataclasses.replace(st, q=np.asarray(st.q) * 1.01).save(src)
    with pytest.raises(RampStarted):
        st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)
    err = capsys.readouterr().err
    assert "not an equilibrium of the current code" in err and "residual" in err
    assert not path.exists()                                # nothing unverified was cached


def test_shipped_states_switched_off_always_ramp(shipped_15N):
    from fingervib.stages import preload as st_preload
    from fingervib.config import config_from_dict
    _, mesh, cache, path, _, RampStarted = shipped_15N
    cfg = config_from_dict({"grip": {"preload": True, "shipped_states": False}})
    assert st_preload.preload_path(cfg, mesh, "coarse", 15.0, cache) == path   # same key
    with pytest.raises(RampStarted):
        st_preload.preload_stage(cfg, mesh, "coarse", 15.0, cache)


def test_cosim_check_points_stay_inside_the_band():
    from fingervib.stages.cosim_check import COSIM_CHECK_BAND_HZ, COSIM_CHECK_FREQS_HZ, nearest_grid_indices
    # the default 200-point grid: its point nearest to 20 Hz is 19.88 Hz, outside the band
    grid = np.geomspace(10.0, 5000.0, 200)
    assert grid[np.argmin(np.abs(grid - 20.0))] == pytest.approx(19.878, abs=1e-3)
    idx = nearest_grid_indices(grid, COSIM_CHECK_FREQS_HZ, COSIM_CHECK_BAND_HZ)
    f = grid[idx]
    assert f.min() >= 20.0 and f.max() <= 1000.0 and f.size == len(COSIM_CHECK_FREQS_HZ)
    assert f.max() == pytest.approx(1000.0, rel=0.04) and f.min() == pytest.approx(20.0, rel=0.04)
    # a coarse grid: each wanted frequency maps to its nearest in-band point, duplicates merged
    np.testing.assert_array_equal(nearest_grid_indices([10, 30, 300, 3000], [20, 25, 1000],
                                                       (20, 1000)), [1, 2])
    with pytest.raises(ValueError, match="20–1000 Hz"):
        nearest_grid_indices([10, 2000], [100], (20, 1000))


def test_sweep_warns_before_a_large_superlu_solve(tmp_path, monkeypatch, capsys):
    """Without PARDISO a default-preset sweep takes days: the sweep says so, with the DOF count
    and the fix, before it starts (the solve itself is stubbed out here)."""
    import dataclasses
    import fe_core.harmonic
    from fingervib.stages import sweep as st_sweep
    from fingervib.cache import StageCache
    from fingervib.config import load_config

    class Stop(Exception):
        pass

    def no_solve(*a, **k):
        raise Stop
    monkeypatch.setattr(fe_core.harmonic, "solve_harmonic", no_solve)
    cfg = load_config()
    cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, backend="superlu",
                                                              method="direct"))

    class Mesh:
        def content_hash(self):
            return "stub"

    class Model:
        n_dof = st_sweep.SUPERLU_WARN_DOF + 1

    for n_dof, warned in ((st_sweep.SUPERLU_WARN_DOF + 1, True), (st_sweep.SUPERLU_WARN_DOF, False)):
        Model.n_dof = n_dof
        with pytest.raises(Stop):
            st_sweep.sweep_stage(cfg, "default", 30.0, StageCache(tmp_path), Mesh(), Model,
                                 n_points=3, progress=False)
        err = capsys.readouterr().err
        assert (f"{n_dof} DOF with SciPy SuperLU" in err) is warned
        assert ('pip install ".[fast]"' in err) is warned


def test_native_fmu_is_checked_against_pythonfmu_and_cached(tmp_path, monkeypatch):
    import shutil

    from fmu_src import build as build_fmu
    from fingervib.stages import fmu as st_fmu
    from tests.fmu_src.synthetic_rom import write_synthetic_stack
    if shutil.which("gcc") is None:
        pytest.skip("gcc is not installed")
    stack = write_synthetic_stack(tmp_path / "stack_abc.npz")
    py_fmu = build_fmu.build_fmu(stack, tmp_path)
    entry = st_fmu.native_fmu_in_out(stack, tmp_path, py_fmu, (10.0, 30.0, 50.0))
    assert entry["built"] and (tmp_path / "FingerFE_native.fmu").exists()
    assert set(entry["max_output_difference_vs_pythonfmu"]) == {"10", "30", "50", "20", "max"}
    assert entry["max_output_difference_vs_pythonfmu"]["max"] <= 1e-9
    # served from the stamp the second time: no build, no comparison
    monkeypatch.setattr(st_fmu, "log", lambda msg: pytest.fail(f"rebuilt: {msg}"))
    assert st_fmu.native_fmu_in_out(stack, tmp_path, py_fmu, (10.0, 30.0, 50.0)) == entry
    # without a compiler the run goes on with the pythonfmu FMU and says why
    monkeypatch.setattr(shutil, "which", lambda name: None)
    messages = []
    monkeypatch.setattr(st_fmu, "log", messages.append)
    entry = st_fmu.native_fmu_in_out(stack, tmp_path / "other", py_fmu, (10.0, 30.0, 50.0))
    assert entry == {"built": False, "reason": "no C compiler (gcc) found"}
    assert any("no C compiler" in m for m in messages)


def test_a_native_fmu_that_disagrees_or_fails_is_left_out_not_fatal(tmp_path, monkeypatch):
    import shutil

    from fmu_src import build as build_fmu
    from fingervib.stages import fmu as st_fmu
    from tests.fmu_src.synthetic_rom import write_synthetic_stack
    if shutil.which("gcc") is None:
        pytest.skip("gcc is not installed")
    stack = write_synthetic_stack(tmp_path / "stack_def.npz")
    py_fmu = build_fmu.build_fmu(stack, tmp_path)
    messages = []
    monkeypatch.setattr(st_fmu, "log", messages.append)
    monkeypatch.setattr(st_fmu, "compare_fmus", lambda a, b, g: {"10": 0.3, "max": 0.3})
    entry = st_fmu.native_fmu_in_out(stack, tmp_path, py_fmu, (10.0, 30.0, 50.0))
    assert entry["built"] is False and "differed" in entry["reason"] and "limit 1e-06" in entry["reason"]
    assert not (tmp_path / "FingerFE_native.fmu").exists()
    assert any(m.startswith("warning:") for m in messages)

    def broken(stack, out):
        raise build_fmu.BuildError("compiling fingerfe_native.c failed: (test)")
    monkeypatch.setattr(st_fmu, "native_fmu_stage", broken)
    entry = st_fmu.native_fmu_in_out(stack, tmp_path, py_fmu, (10.0, 30.0, 50.0))
    assert entry == {"built": False, "reason": "compiling fingerfe_native.c failed: (test)"}
