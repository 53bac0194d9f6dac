"""The co-simulation master's per-step loop, compiled from C when a compiler is available.

``fingervib.cosim`` steps an FMU through fmpy's ``FMU2Slave`` (instantiate, initialise,
terminate). The per-communication-step part - three FMI calls, and for the palm/arm coupling one
small matrix product - costs ~5 µs per step from Python on the 2-core machine this was measured
on, more than the native finger FMU's step itself; at 20 kHz that alone caps the real-time
factor near 10. ``native/cosim_kernel.c`` is that loop in C: it calls the FMU's own
``fmi2SetReal``/``fmi2DoStep``/``fmi2GetReal`` entry points (so it works with any FMI 2.0 CS FMU,
the pythonfmu one included) and does the same arithmetic as the Python loop of
``FingerFmu.run_rows``, which stays as the fallback and as the reference the tests compare with.

It is compiled once per source version with gcc (or cc) into ``<cache>/native/`` (the cache
root ``--cache-dir`` names: :func:`set_cache_root`) and loaded with ctypes. A library in the
cache runs code in every process that loads it, and in a shared cache anyone who can write
there could swap it (issue 24), so: its sha256 is recorded at build time beside it
(``.sha256``); it is loaded only if both files are owned by this user and writable by no one
else (mode 0644, whatever the umask) and its bytes match the hash; and the bytes checked are
the ones loaded (copied into a private temporary directory first: no swap between check and
load). Anything else is rebuilt. Choose with ``FINGERVIB_MASTER``: ``auto`` (default: the C loop if it builds, else
Python), ``python``, or ``native`` (an error if it cannot be built).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import sys
from pathlib import Path

SOURCE = Path(__file__).resolve().parent / "native" / "cosim_kernel.c"
MODES = ("auto", "python", "native")

_cache: dict[str, object] = {}


class KernelError(RuntimeError):
    """The C master loop was asked for (FINGERVIB_MASTER=native) and cannot be built."""


def mode() -> str:
    m = os.environ.get("FINGERVIB_MASTER", "auto").strip().lower() or "auto"
    if m not in MODES:
        raise KernelError(f"FINGERVIB_MASTER={m!r} is not one of {', '.join(MODES)}")
    return m


def _compile(lib: Path) -> None:
    from fmu_src.platforms import c_compiler
    cc = c_compiler()
    if cc is None:
        raise KernelError("no C compiler (gcc or cc) found")
    lib.parent.mkdir(parents=True, exist_ok=True)
    tmp = lib.with_name(f"{lib.name}.{os.getpid()}.tmp")
    cmd = [cc, "-O2", "-std=c99", "-fPIC", "-shared", str(SOURCE), "-o", str(tmp)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise KernelError(f"compiling {SOURCE.name} failed: {r.stderr.strip()}")
    data = tmp.read_bytes()
    os.chmod(tmp, 0o644)  # writable by no one else, whatever the umask: it is code
    from fe_core.atomic import atomic_write
    atomic_write(_hash_path(lib), lambda fh: fh.write(hashlib.sha256(data).hexdigest().encode()))
    os.chmod(_hash_path(lib), 0o644)
    tmp.replace(lib)  # atomic: another process never loads a half-written library


def _hash_path(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def verified_bytes(lib: Path) -> bytes | None:
    """The library's bytes if it and its recorded hash are ours, writable by no one else, and
    agree (None: rebuild it)."""
    h = _hash_path(lib)
    try:
        for p in (lib, h):
            st = p.stat()
            if (hasattr(os, "geteuid") and st.st_uid != os.geteuid()) or st.st_mode & 0o022:
                return None
        data, want = lib.read_bytes(), h.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return data if hashlib.sha256(data).hexdigest() == want else None


def _load_private(data: bytes) -> ctypes.CDLL:
    """ctypes-load ``data`` from a private copy (the bytes just verified, not the cache file,
    which could be swapped between the check and the load)."""
    import shutil
    import tempfile
    d = Path(tempfile.mkdtemp(prefix="fingervib-kernel-"))
    try:
        p = d / "cosim_kernel.so"
        p.write_bytes(data)
        return _load(p)
    finally:  # the mapping stays valid after the unlink
        shutil.rmtree(d, ignore_errors=True)


_CACHE_ROOT: list[Path] = []


def set_cache_root(cache_dir) -> None:
    """The cache root a CLI run uses (``--cache-dir``): the kernel is built under it."""
    _CACHE_ROOT[:] = [Path(cache_dir)] if cache_dir is not None else []


def _load(lib: Path) -> ctypes.CDLL:
    dll = ctypes.CDLL(str(lib))
    vp, sz, lg, dbl = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_long, ctypes.c_double
    pint = ctypes.POINTER(ctypes.c_int)
    dll.fv_run_rows.argtypes = [vp, vp, vp, vp, vp, sz, vp, sz, vp, lg, lg, lg, lg,
                                vp, vp, vp, lg, dbl, dbl, pint]
    dll.fv_run_rows.restype = lg
    return dll


def library_path(cache_dir: Path | None = None) -> Path:
    from fingervib.cache import default_cache_dir
    tag = hashlib.sha256(SOURCE.read_bytes() + sys.platform.encode()).hexdigest()[:16]
    suffix = ".dll" if sys.platform.startswith("win") else ".so"
    root = cache_dir or (_CACHE_ROOT[0] if _CACHE_ROOT else None) or default_cache_dir()
    return Path(root) / "native" / f"cosim_kernel_{tag}{suffix}"


def kernel(cache_dir: Path | None = None):
    """The loaded C kernel, or None when the Python loop is to be used (see module docstring).
    Built on first use; a library in the cache that does not load is rebuilt."""
    m = mode()
    if m == "python":
        return None
    if "dll" in _cache:
        return _cache["dll"]
    if m == "auto" and "failed" in _cache:
        return None
    lib = library_path(cache_dir)
    try:
        data = verified_bytes(lib)
        if data is None:  # missing, foreign, writable by others or altered: build it again
            lib.unlink(missing_ok=True)
            _compile(lib)
            data = verified_bytes(lib)
            if data is None:
                raise KernelError(f"{lib} cannot be verified after building it (owner or "
                                  f"mode of {lib.parent})")
        dll = _load_private(data)
    except (KernelError, OSError) as exc:
        if m == "native":
            raise KernelError(f"FINGERVIB_MASTER=native but the C master loop cannot be built: {exc}") from exc
        _cache["failed"] = str(exc)
        return None
    _cache["dll"] = dll
    return dll


def reason_unavailable() -> str | None:
    """Why the Python loop is used (None if the C kernel is loaded or was not tried)."""
    return _cache.get("failed")  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# One BLAS thread while the master loop runs
# ----------------------------------------------------------------------------------------------

def single_blas_thread():
    """Context manager: every loaded OpenBLAS runs one thread inside, as many as before after
    (``fmu_src.blas.blas_threads(1)``). Why: spinning OpenBLAS workers take the core the master
    loop and the FMU run on; the co-simulation's own numpy work is small, so one thread costs it
    nothing."""
    from fmu_src.blas import blas_threads
    return blas_threads(1)
