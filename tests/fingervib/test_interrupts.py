"""Real signals to a real ``fingervib sweep`` subprocess on the coarse preset (issue 24, items
1–2): Ctrl-C / SIGTERM stop a running sweep within 5 s with exit 130 / 143 and one line, and a
SIGKILL of the main process leaves no worker behind (checked by PID in /proc); a signal
while the console script is still importing the CLI is one line and 130 / 143 too.

The sweep's cache key includes its frequency grid, so an odd ``--n-freq`` that no other test
uses keeps these runs from ever finding a finished sweep in the cache. The mesh and the 30 N
preload come from the cache (``$FINGERVIB_CACHE``; the first run copies the shipped state).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


def _ppid(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc: psutil is not installed)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            pp = _ppid(int(d.name))
            if pp is not None:
                parent[int(d.name)] = pp
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parent.items() if p in frontier} - out
        out |= frontier
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _default_sigint():
    # a shell's background job starts with SIGINT ignored, and Python then installs no
    # KeyboardInterrupt handler: the child gets the default disposition whoever runs the tests
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Run:
    """``python -m fingervib.cli ARGS`` with stderr collected by a thread (tqdm writes \\r)."""

    def __init__(self, args: list[str], env: dict | None = None):
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg",
               "OPENBLAS_NUM_THREADS": "1", **(env or {})}
        self.p = subprocess.Popen([sys.executable, "-m", "fingervib.cli", *args], cwd=ROOT,
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  start_new_session=True, preexec_fn=_default_sigint)
        self.err = b""
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for chunk in iter(lambda: self.p.stderr.read1(4096), b""):
            self.err += chunk

    def wait_for(self, text: str, timeout_s: float) -> None:
        t0 = time.monotonic()
        while text.encode() not in self.err:
            if self.p.poll() is not None:
                pytest.fail(f"exited {self.p.returncode} before {text!r}: {self.err.decode()[-2000:]}")
            if time.monotonic() - t0 > timeout_s:
                self.p.kill()
                pytest.fail(f"no {text!r} within {timeout_s} s: {self.err.decode()[-2000:]}")
            time.sleep(0.1)

    def stop_after(self, sig: int, timeout_s: float = 30.0) -> tuple[int, float]:
        t0 = time.monotonic()
        os.kill(self.p.pid, sig)
        try:
            rc = self.p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.p.kill()
            rc = self.p.wait()
        self._t.join(5)
        return rc, time.monotonic() - t0


def _sweep(tmp_path, n_freq: int, method: str = "direct", cache_dir=None, env=None) -> Run:
    """A coarse 30 N sweep; ``direct`` runs its solves on the worker pool these tests stop,
    ``reduced_basis`` (the default method) builds its basis in the main process."""
    conf = tmp_path / "method.toml"
    conf.write_text(f'[solver]\nmethod = "{method}"\n')
    return Run(["sweep", "--preset", "coarse", "--grip", "30", "--n-freq", str(n_freq),
                "--no-vtu", "--config", str(conf), "--out", str(tmp_path / "out")]
               + (["--cache-dir", str(cache_dir)] if cache_dir else []), env=env)


def _wait_for_workers(run: Run, n: int = 2, timeout_s: float = 120) -> set[int]:
    t0 = time.monotonic()
    while len(kids := descendants(run.p.pid)) < n:
        if run.p.poll() is not None or time.monotonic() - t0 > timeout_s:
            pytest.fail(f"no {n} workers: {run.err.decode()[-2000:]}")
        time.sleep(0.1)
    return kids


@pytest.mark.parametrize("phase", ["starting", "solving"])
@pytest.mark.parametrize("sig, status, word", [(signal.SIGINT, 130, "interrupted"),
                                               (signal.SIGTERM, 143, "terminated")])
def test_signal_stops_a_running_sweep_within_5_s(tmp_path, sig, status, word, phase):
    """``starting``: the signal as the sweep's progress line appears (the model is being
    handed to the workers); ``solving``: 2 s after both workers are up."""
    run = _sweep(tmp_path, 173)
    run.wait_for("harmonic (", 300)
    kids = set()
    if phase == "solving":
        kids = _wait_for_workers(run)
        time.sleep(2.0)
        kids = descendants(run.p.pid)
    rc, dt = run.stop_after(sig)
    print(f"{signal.Signals(sig).name} while {phase} → exit {rc} in {dt:.2f} s")
    err = run.err.decode()
    assert rc == status, err[-2000:]
    assert dt <= 5.0
    last = err.strip().splitlines()[-1]
    assert word in last and "Traceback" not in err, err[-3000:]
    time.sleep(0.5)
    assert not {k for k in kids if alive(k)}, "workers outlived the main process"
    assert not [p for p in Path("/proc").iterdir() if p.name.isdigit()
                and _ppid(int(p.name)) == run.p.pid and alive(int(p.name))]
    assert not (tmp_path / "out" / "summary.json").exists()


def test_sigkill_of_the_main_process_leaves_no_orphan_workers_and_no_temp_file(tmp_path):
    """Also nothing in the temp directory (its own ``$TMPDIR`` here): the workers' start-up
    file, the pickled model (~100 MB on the default preset), was left in /tmp by every
    killed sweep."""
    tmp = tmp_path / "tmpdir"
    tmp.mkdir()
    run = _sweep(tmp_path, 179, env={"TMPDIR": str(tmp)})
    run.wait_for("harmonic (", 300)
    _wait_for_workers(run, 3)  # two solve workers and multiprocessing's resource tracker
    time.sleep(2.0)
    kids = descendants(run.p.pid)
    run.stop_after(signal.SIGKILL)
    t0 = time.monotonic()
    while {k for k in kids if alive(k)} and time.monotonic() - t0 < 10:
        time.sleep(0.2)
    left = {k for k in kids if alive(k)}
    print(f"SIGKILL: {len(kids)} descendants gone in {time.monotonic() - t0:.2f} s")
    assert not left, f"orphans: {left}"
    assert sorted(p.name for p in tmp.iterdir()) == []


@pytest.mark.parametrize("sig, status, word", [(signal.SIGINT, 130, "interrupted"),
                                               (signal.SIGTERM, 143, "terminated")])
def test_signal_stops_a_reduced_basis_sweep_within_5_s(tmp_path, sig, status, word):
    """The default sweep: the signal once the greedy has added its first expansion point (a
    PARDISO factorisation runs in the main process and delays the signal by at most its
    length, ~0.5 s on coarse)."""
    # its own cache: a finished sweep of an earlier run would be served, never interrupted
    run = _sweep(tmp_path, 181, method="reduced_basis", cache_dir=tmp_path / "cache")
    run.wait_for("reduced basis: +", 300)
    rc, dt = run.stop_after(sig)
    print(f"{signal.Signals(sig).name} during the reduced basis → exit {rc} in {dt:.2f} s")
    err = run.err.decode()
    assert rc == status, err[-2000:]
    assert dt <= 5.0
    assert word in err.strip().splitlines()[-1] and "Traceback" not in err, err[-3000:]
    assert not (tmp_path / "out" / "summary.json").exists()


#: the console script pip generates for ``[project.scripts]`` (``module:function``), with an
#: import hook first that sends the process a real signal when ``TRIP`` is first imported
_EARLY = '''
import os, signal, sys
TRIP, SIG = sys.argv.pop(1), getattr(signal, sys.argv.pop(1))

class Trip:
    def find_spec(self, name, path=None, target=None):
        if name == TRIP:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), SIG)
        return None

sys.meta_path.insert(0, Trip())
from {module} import {func}
sys.exit({func}())
'''


def _console_script() -> str:
    import tomllib
    entry = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]["fingervib"]
    module, func = entry.split(":")
    return _EARLY.format(module=module, func=func)


@pytest.mark.parametrize("trip, sig, status, word", [
    ("numpy", "SIGINT", 130, "interrupted"),             # the CLI's heavy imports
    ("fingervib.config", "SIGINT", 130, "interrupted"),
    ("argparse", "SIGTERM", 143, "terminated"),          # the first thing the CLI imports
])
def test_a_signal_during_the_clis_own_imports_is_one_line(trip, sig, status, word):
    """A signal while the console script is still importing the CLI (before ``cli.main()``
    has set anything up): one line and 130 / 143, no traceback. ``sweep --help`` would exit
    0 if the signal never came."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", _console_script(), trip, sig, "sweep", "--help"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
                       preexec_fn=_default_sigint)
    err = r.stderr.strip().splitlines()
    assert r.returncode == status, r.stderr[-3000:]
    assert len(err) == 1 and err[0].startswith("fingervib sweep:") and word in err[0], err
    assert "usage:" not in r.stdout  # stopped before the help was printed
