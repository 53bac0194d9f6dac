"""Outputs complete-or-absent, one run per summary.json, one file mode (issue 24, items 3, 4,
12; the mode also for the ROM files inside the cache). The sweep tests reuse the coarse 30 N
sweep of the default config from the cache (``$FINGERVIB_CACHE``; ~100 s once when cold, ~5 s
warm)."""
from __future__ import annotations

import json
import os
import signal
import stat
import time

import numpy as np
import pytest

from fe_core.atomic import atomic_path, atomic_write
from fingervib.config import load_config
from fingervib.outputs.manifest import OutputSet, run_identity, verify


def _ident(verb="sweep", grips=(30.0,), n_freq=200):
    return run_identity(verb, "coarse", load_config(None), grips, n_freq)


def _write(outs, name, text):
    p = atomic_write(outs.path(name), lambda fh: fh.write(text.encode()))
    outs.record(p)
    return p


def test_a_failure_mid_write_leaves_no_summary_claiming_completeness(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, _ident()) as outs:
        _write(outs, "a.csv", "1")
        outs.finish({"preset": "coarse"})
    assert verify(out) == []
    with pytest.raises(RuntimeError, match="disk full"):
        with OutputSet(out, _ident()) as outs:
            _write(outs, "a.csv", "2")
            raise RuntimeError("disk full")
    assert not (out / "summary.json").exists()
    partial = json.loads((out / "summary.partial.json").read_text())
    assert partial["complete"] is False and list(partial["files"]) == ["a.csv"]
    assert "disk full" in partial["error"]


def test_an_interrupt_mid_write_is_recorded_as_partial(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with OutputSet(out, _ident()) as outs:
            _write(outs, "a.csv", "1")
            raise KeyboardInterrupt
    assert not (out / "summary.json").exists()
    assert json.loads((out / "summary.partial.json").read_text())["complete"] is False


def test_another_run_in_out_is_replaced_whole(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")  # not in any manifest: never touched
    with OutputSet(out, _ident(grips=(15.0, 30.0), n_freq=200)) as outs:
        _write(outs, "transmissibility_15N.csv", "15")
        _write(outs, "transmissibility_30N.csv", "30")
        outs.finish({"solver": {"n_freq": 200}})
    with OutputSet(out, _ident(grips=(30.0,), n_freq=2)) as outs:
        _write(outs, "transmissibility_30N.csv", "30 again")
        doc = outs.finish({"solver": {"n_freq": 2}})
    err = capsys.readouterr().err
    assert err.count("replaced whole") == 1 and "15" in err
    assert not (out / "transmissibility_15N.csv").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert list(doc["files"]) == ["transmissibility_30N.csv"] and doc["run"]["n_freq"] == 2
    assert verify(out) == [] and not (out / "summary.partial.json").exists()


def test_a_manifest_never_deletes_outside_out(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (out / "summary.json").write_text(json.dumps({"run": {"verb": "x"},
                                                  "files": {"../victim.txt": {}}}))
    with OutputSet(out, _ident()) as outs:
        outs.finish({})
    assert victim.read_text() == "keep"


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_every_writer_gives_the_umask_mode(tmp_path, umask):
    import meshio

    from fingervib.outputs.figures import plot_transmissibility
    old = os.umask(umask)
    try:
        want = 0o666 & ~umask
        a = atomic_write(tmp_path / "a.json", lambda fh: fh.write(b"{}"))
        with atomic_path(tmp_path / "m.vtu", suffix=".vtu") as tmp:
            meshio.write(tmp, meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]))
        f = np.geomspace(10, 100, 5)
        png = plot_transmissibility(tmp_path / "t.png",
                                    {30.0: (f, {s: f for s in ("distal", "middle", "proximal")})})
        for p in (a, tmp_path / "m.vtu", png):
            assert stat.S_IMODE(p.stat().st_mode) == want, (p, oct(p.stat().st_mode))
        assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json", "m.vtu", "t.png"]
    finally:
        os.umask(old)


def test_sweep_writer_failing_midway_in_process(tmp_path, monkeypatch):
    """The real sweep verb with its VTU writer failing after the CSV: exit 1, no summary.json,
    summary.partial.json lists what was written."""
    from fingervib import cli
    from fingervib.outputs import vtu

    def broken(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(vtu, "write_modes_vtu", broken)
    out = tmp_path / "out"
    assert cli.main(["sweep", "--preset", "coarse", "--grip", "30", "--quiet",
                     "--out", str(out)]) == 1
    assert not (out / "summary.json").exists()
    partial = json.loads((out / "summary.partial.json").read_text())
    assert list(partial["files"]) == ["transmissibility_30N.csv"]


def test_run_interrupted_in_its_rom_stage_keeps_the_sweeps_outputs(tmp_path, monkeypatch,
                                                                    capsys):
    """``fingervib run`` (one grip level, the coarse 30 N sweep from the cache) with Ctrl-C in
    its ROM stage (simulated: the stage raises KeyboardInterrupt): exit 130 with one line, no
    summary.json, and summary.partial.json holds the sweep's summary entries (the same as a
    complete run's) beside the CSV, VTU and figure it lists with their hashes."""
    import hashlib

    from fingervib import cli, verbs

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(verbs, "rom_stack_stage", interrupted)
    conf = tmp_path / "one_level.toml"
    conf.write_text("[grip]\nlevels_N = [30.0]\n")
    out = tmp_path / "out"
    assert cli.main(["run", "--preset", "coarse", "--config", str(conf), "--quiet",
                     "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("fingervib run: interrupted"), err
    assert not (out / "summary.json").exists()
    partial = json.loads((out / "summary.partial.json").read_text())
    assert partial["complete"] is False and partial["error"] == "KeyboardInterrupt"
    assert partial["run"]["verb"] == "run" and partial["preset"] == "coarse"
    assert set(partial["files"]) == {"transmissibility_30N.csv", "modes_30N.vtu",
                                     "transmissibility.png"}
    for name, info in partial["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == info["sha256"], name
    assert partial["solver"]["n_freq"] == 200 and partial["mesh"]["tets"] > 0
    level = partial["grip_levels"]["30"]
    csv = np.loadtxt(out / "transmissibility_30N.csv", delimiter=",", skiprows=1)
    assert csv.shape == (200, 4)
    for j, seg in enumerate(("distal", "middle", "proximal"), 1):  # the CSV beside them
        e = level["segments"][seg]
        assert 20.0 < e["resonance_Hz"] < 1000.0
        assert e["T_at_f_min"] == pytest.approx(csv[0, j], rel=1e-6)  # summary's 7 digits
    assert "rom" not in partial and "cosim" not in partial


def test_sigkill_during_the_write_phase_leaves_the_complete_set_or_no_summary(tmp_path):
    """Real SIGKILLs of a real sweep (served from the cache, so the write phase starts a few
    seconds in) at several moments of its write phase: summary.json is then either absent or
    lists a set of files that are all there with their hashes."""
    from tests.fingervib.test_interrupts import Run
    seen = set()
    for delay in (0.0, 0.3, 0.7, 1.2, 2.0, 4.0):
        out = tmp_path / f"out{delay}"
        run = Run(["sweep", "--preset", "coarse", "--grip", "30", "--out", str(out)])
        run.wait_for("[fingervib] sweep 30 N", 300)
        time.sleep(delay)
        rc, _ = run.stop_after(signal.SIGKILL)
        complete = (out / "summary.json").exists()
        seen.add(complete)
        if complete:
            assert verify(out) == [], delay
        print(f"SIGKILL {delay} s into the write phase: rc {rc}, complete {complete}, "
              f"{sorted(p.name for p in out.iterdir()) if out.exists() else None}")
    assert False in seen  # at least one kill landed inside the write phase


def _tiny_rom():
    from fe_core.rom import ReducedModel
    return ReducedModel(A=-np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 2)), D=np.zeros((1, 1)),
                        input_names=("u",), output_names=("y",),
                        poles=np.array([-1.0 + 0j, -1.0 + 0j]), sample_freqs_hz=np.array([1.0, 2.0]))


def _cache_writers():
    from tests.fmu_src.synthetic_rom import write_synthetic_stack
    return {"ReducedModel.save": lambda p: _tiny_rom().save(p),
            "romdata.save_rom_stack": write_synthetic_stack}


@pytest.mark.parametrize("writer", sorted(_cache_writers()))
@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_the_cache_internal_writers_give_the_umask_mode(tmp_path, umask, writer):
    """The ROM files of the cache (``fe_core.rom``'s ReducedModel, ``fmu_src.romdata``'s
    stack) follow the one mode rule, and their temporary is gone once they are written."""
    old = os.umask(umask)
    try:
        p = _cache_writers()[writer](tmp_path / "rom" / "x.npz")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, oct(p.stat().st_mode)
    assert [x.name for x in (tmp_path / "rom").iterdir()] == ["x.npz"]


@pytest.mark.parametrize("writer", sorted(_cache_writers()))
def test_a_cache_internal_write_failing_midway_leaves_nothing(tmp_path, monkeypatch, writer):
    """``np.savez`` dying after part of the file: no file under the name and no temporary
    (the stack's writer left ``x.npz.tmp.npz``, a valid-looking name, in the cache)."""
    def broken(file, **arrays):
        fh = file if hasattr(file, "write") else open(file, "wb")  # a handle, or a path
        fh.write(b"PK\x03\x04 half a zip")
        fh.flush()
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="No space"):
        _cache_writers()[writer](tmp_path / "rom" / "x.npz")
    assert list((tmp_path / "rom").iterdir()) == []
