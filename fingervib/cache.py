"""A content-addressed cache of pipeline stages.

Each stage result is stored as ``<stage>-<hash>.npz`` (arrays) + ``.json`` (metadata) under the
cache directory, the hash taken over everything the stage depends on (its inputs' JSON form and
a code version). Writes are atomic (temporary file + ``os.replace``), so an interrupted run never
leaves a half-written entry, and entries of other inputs (other grip levels) are never touched.
An entry that exists but cannot be read, records another key, or lacks a field its stage
reads (:data:`SCHEMAS`) is **recomputed**, with one warning line naming the file (issue 24: a
parsing entry without ``freqs_Hz`` gave a bare ``KeyError``, and a corrupt sweep stopped the
run where a corrupt mesh was recomputed); the new result overwrites it atomically. (A preload
state is not a StageCache entry: ``stages.preload.load_preload`` refuses an unreadable one,
naming the file, because its ramp takes minutes.)
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fe_core.atomic import atomic_write

CODE_VERSION = "0.1.0"


def default_cache_dir() -> Path:
    env = os.environ.get("FINGERVIB_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "fingervib"


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **{k: _jsonable(v) for k, v in
                                                   dataclasses.asdict(obj).items()}}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": hashlib.sha256(np.ascontiguousarray(obj).tobytes()).hexdigest(),
                "shape": list(obj.shape), "dtype": str(obj.dtype)}
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def stage_key(stage: str, *inputs: Any) -> str:
    """Hash of a stage's name, the code version and its inputs (dataclasses, dicts, arrays)."""
    blob = json.dumps([stage, CODE_VERSION, _jsonable(list(inputs))], sort_keys=True,
                      default=repr).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path: Path, **arrays: np.ndarray) -> None:
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


#: What each stage reads back from its entry: (array names, metadata keys). An entry missing
#: one is invalid. Kept here, beside the loader, so the stages need no change to be checked.
SCHEMAS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "sweep": (("freqs_Hz", "Y", "nodal_fields"),
              ("output_names", "n_dof", "n_nodes", "n_tets", "element_order", "backend",
               "n_freq", "factor_s_mean")),
    "finger_rom": (("A", "B", "C", "D", "poles", "sample_freqs_hz", "holdout_freqs_hz",
                    "band_limits_hz", "band_targets_pct", "error_estimate_pct",
                    "holdout_error_pct", "curve_error_pct"),
                   ("input_names", "output_names", "band_names", "converged", "n_solves",
                    "name", "grip_force_N", "rom_meta")),
    "cosim_check": ((), ("entry",)),
}


def _invalid(stage: str, arrays: dict, info: Any) -> str | None:
    """Why an entry that parsed is unusable (None: it is usable)."""
    if not isinstance(info, dict):
        return "its .json is not an object"
    want_arrays, want_meta = SCHEMAS.get(stage, ((), ()))
    missing = [f"array {a!r}" for a in want_arrays if a not in arrays] + \
              [f"field {m!r}" for m in want_meta if m not in info]
    return f"it lacks {', '.join(missing)}" if missing else None


class StageCache:
    """Stores ``(arrays, meta)`` pairs by stage name and key."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else default_cache_dir()

    def paths(self, stage: str, key: str) -> tuple[Path, Path]:
        base = self.root / f"{stage}-{key}"
        return base.with_suffix(".npz"), base.with_suffix(".json")

    def load(self, stage: str, key: str) -> tuple[dict[str, np.ndarray], dict] | None:
        npz, meta = self.paths(stage, key)
        if not (npz.exists() and meta.exists()):
            return None
        try:
            info = json.loads(meta.read_text(encoding="utf-8"))
            with np.load(npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:
            why = f"it cannot be read ({type(exc).__name__}: {exc})"
        else:
            why = _invalid(stage, arrays, info)
            if why is None and info.get("key") != key:
                why = f"it records key {info.get('key')!r}, expected {key!r}"
        if why is not None:
            from fingervib.progress import log
            log(f"warning: cache entry {npz} is invalid ({why}); recomputing it")
            return None
        return arrays, info

    def lock(self, stage: str, key: str) -> "KeyLock":
        """Held while this process computes ``stage``/``key`` (:class:`KeyLock`): look the
        entry up again inside it, another process may have stored it meanwhile."""
        return key_lock(self.root, f"{stage}-{key}")

    def store(self, stage: str, key: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
        npz, meta_path = self.paths(stage, key)
        atomic_savez(npz, **arrays)
        # metadata last: an entry counts only when both files exist
        atomic_write_text(meta_path, json.dumps({**meta, "key": key, "stage": stage,
                                                 "code_version": CODE_VERSION}, indent=1,
                                                default=repr))


# ---------------------------------------------------------------------------------------------
# One computation per key across processes (issue 23: study points on several Dask workers
# share one cache directory; two points needing the same mesh, preload state or sweep must not
# both compute it). A lock file created with O_CREAT | O_EXCL is atomic on a local or NFSv3+
# file system; the holder rewrites its mtime every LOCK_HEARTBEAT_S, so a holder killed on
# another host is recognised by a stale mtime, and one killed on this host at once (its pid is
# gone): a killed Dask worker's point is retried elsewhere and must not wait for it forever.

#: the holder touches its lock this often; a lock untouched for LOCK_STALE_S is broken
LOCK_HEARTBEAT_S = 5.0
LOCK_STALE_S = 60.0


def _lock_owner() -> str:
    import socket
    return f"{socket.gethostname()} {os.getpid()}"


def _pid_alive(pid: int) -> bool:
    """``pid`` runs on this host. A killed process its parent has not reaped yet (a zombie,
    state Z in /proc) is dead: signal 0 still reaches it."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True        # no /proc: signal 0 is all there is
    return state not in ("Z", "X")


def _lock_is_stale(path: Path) -> bool:
    import socket
    import time
    try:
        owner = path.read_text(encoding="utf-8").split()
        age = time.time() - path.stat().st_mtime
    except (OSError, UnicodeDecodeError):
        return False           # gone meanwhile (or being written): look again
    if len(owner) == 2 and owner[0] == socket.gethostname():
        # this host: the pid decides (a holder busy in a long C call that holds the GIL may
        # miss its heartbeat, it is still alive)
        try:
            return not _pid_alive(int(owner[1]))
        except ValueError:
            pass
    return age > LOCK_STALE_S   # another host's holder: only its heartbeat tells


def _refuse_bootstrap_wait(path: Path) -> None:
    """A spawned worker re-runs its parent's ``__main__`` before it starts working; in a script
    without an ``if __name__ == "__main__":`` guard that reaches the parent's own lock, and
    waiting for it would hang both processes for good (measured: a script calling mesh_stage at
    top level sat in a futex wait for 10 minutes). Refuse it in one line instead."""
    import multiprocessing
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise RuntimeError(
            f"a fingervib worker process re-ran the top level of the calling script and asked "
            f"for {path.name}, which its parent holds: put the script's calls under "
            f"'if __name__ == \"__main__\":' (worker processes are spawned)")


class KeyLock:
    """``with KeyLock(path): ...`` holds ``path`` (created O_EXCL) for the block, waiting while
    another live process holds it. Use it around "look in the cache, else compute and store":
    the waiter then finds the holder's entry instead of computing it again."""

    def __init__(self, path: Path, poll_s: float = 0.2, on_wait=None):
        self.path, self.poll_s, self.on_wait = Path(path), poll_s, on_wait
        self._stop = None
        self.waited = False

    def _try_create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(_lock_owner())
        return True

    def _break_stale(self) -> None:
        # rename first: of two waiters that both found it stale only one moves it away; the
        # other's rename fails and it looks again
        tomb = self.path.with_name(f"{self.path.name}.stale.{os.getpid()}")
        try:
            os.rename(self.path, tomb)
        except FileNotFoundError:
            return
        from fingervib.progress import log
        log(f"warning: broke the stale lock {self.path} ({tomb.read_text(errors='replace')})")
        tomb.unlink(missing_ok=True)

    def __enter__(self) -> "KeyLock":
        import threading
        import time
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while not self._try_create():
            _refuse_bootstrap_wait(self.path)
            if not self.waited and self.on_wait is not None:
                self.on_wait(self.path)
            self.waited = True
            if _lock_is_stale(self.path):
                self._break_stale()
                continue
            time.sleep(self.poll_s)
        self._stop = threading.Event()

        def heartbeat(stop=self._stop, path=self.path):
            while not stop.wait(LOCK_HEARTBEAT_S):
                try:
                    os.utime(path)
                except OSError:
                    return
        threading.Thread(target=heartbeat, daemon=True, name=f"lock {self.path.name}").start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.path.unlink(missing_ok=True)


def key_lock(root: Path, name: str) -> KeyLock:
    """The lock of cache entry ``name`` under ``root`` (``root/locks/<name>.lock``), logging one
    line when another process holds it."""
    from fingervib.progress import log
    return KeyLock(Path(root) / "locks" / f"{name}.lock",
                   on_wait=lambda p: log(f"waiting for {p.stem}: another process computes it"))


#: where a run's temporary files go: ``<cache>/tmp/<host>-<pid>-<random>/`` (run_temp_dir)
TMP_DIR = "tmp"


@contextlib.contextmanager
def run_temp_dir(root: Path):
    """This process's temporary directory for the block, under ``<root>/tmp``, not the
    system's: ``tempfile.tempdir`` and ``$TMPDIR`` (for the workers, gcc, fmpy and pythonfmu
    it starts) point into it, and it is removed at the end. A run killed by SIGKILL (or the
    OOM killer) left its FMU staging folders, gcc's assembler files and fmpy's extractions in
    /tmp for good (issue 24); now they stay in the cache, and the next run on this host
    removes the folders of processes that are gone."""
    import secrets
    import shutil
    import socket
    import tempfile
    base = Path(root) / TMP_DIR
    base.mkdir(parents=True, exist_ok=True)
    host = socket.gethostname()
    for d in base.iterdir():  # left by killed runs of this host (another host's: its own)
        h, _, rest = d.name.rpartition("-")[0].rpartition("-")
        try:
            pid = int(rest)
        except ValueError:
            continue
        if h == host and pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(d, ignore_errors=True)
    d = base / f"{host}-{os.getpid()}-{secrets.token_hex(4)}"
    d.mkdir()
    old_tempdir, old_env = tempfile.tempdir, os.environ.get("TMPDIR")
    tempfile.tempdir, os.environ["TMPDIR"] = str(d), str(d)
    try:
        yield d
    finally:
        tempfile.tempdir = old_tempdir
        if old_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = old_env
        shutil.rmtree(d, ignore_errors=True)
