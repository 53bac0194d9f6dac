"""Worker processes that stop when asked and die with their parent.

``concurrent.futures.ProcessPoolExecutor`` used as a context manager waits, on any exception
(Ctrl-C included), for every queued task: a coarse sweep took 50–156 s to exit after SIGINT
and then threw the work away (issue 24). And a worker blocked on its pipe outlives a parent
killed by SIGKILL or the OOM killer, holding ~0.6 GB each. :func:`worker_pool` fixes both:

- each worker asks the kernel for SIGKILL when its parent dies (Linux ``PR_SET_PDEATHSIG``),
  and ignores SIGINT: a Ctrl-C sent to the whole process group is the parent's to handle, a
  worker printing its own KeyboardInterrupt traceback would only be noise;
- on any exception leaving the block (KeyboardInterrupt, SIGTERM turned into one, an error)
  the pending futures are cancelled and the workers terminated at once (killed if they do not
  exit within a second), instead of being waited for.

:func:`run_in_child` runs one call in such a worker: for C code that does not return to the
interpreter for a long time (gmsh meshing), so that Ctrl-C is handled within milliseconds.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """In a child: SIGKILL when the parent dies (Linux); exit now if it already has."""
    if sys.platform.startswith("linux"):
        import ctypes
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the watchdog below
            pass
    else:  # pragma: no cover - not Linux: poll the parent's pid
        import threading
        import time

        def watch():
            while os.getppid() == parent_pid:
                time.sleep(0.5)
            os._exit(1)
        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _init(parent_pid: int, initializer, initargs_file) -> None:
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the parent held SIGINT/SIGTERM while starting this process; the mask is inherited
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    if initializer is not None:
        import pickle
        with open(initargs_file, "rb") as fh:
            initargs = pickle.load(fh)
        initializer(*initargs)


def stop_workers(ex, timeout_s: float = 1.0) -> None:
    """Cancel ``ex``'s queued futures and terminate its processes, without waiting for work."""
    # _processes (pid → Process) is private, but the executor has no public way to stop a
    # running task; without it shutdown(cancel_futures=True) still waits for the running ones
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    # SIGKILL, not SIGTERM: a worker holds nothing to clean up (its factors are memory), and
    # one still starting has SIGTERM blocked (the mask _signals_deferred held at its spawn is
    # inherited until _init clears it): terminate() then waited out its join timeout
    for p in procs:
        with contextlib.suppress(Exception):
            p.kill()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout_s)


@contextlib.contextmanager
def _signals_deferred():
    """Hold SIGINT/SIGTERM while a worker is being started: the executor starts one on submit,
    writing the pickled initargs (the whole model, ~100 MB) into the child's pipe; an
    interrupt in the middle left a child, not yet known to the executor, dying on a truncated
    pickle with a traceback. Held signals are delivered (and raise) when the submit returns."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _Pool:
    """The executor, whose ``submit`` starts workers with the interrupts held."""

    def __init__(self, ex):
        self._ex = ex

    def submit(self, fn, *args, **kwargs):
        with _signals_deferred():
            return self._ex.submit(fn, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._ex, name)


@contextlib.contextmanager
def _unnamed_file():
    """``(fd, path)``: a temporary file for the workers to read the initializer's arguments
    from, which no kill of this process can leave behind. On Linux it has no name at all
    (``O_TMPFILE``, or ``mkstemp`` unlinked before anything is written) and the workers open
    it as ``/proc/<this pid>/fd/<fd>`` while this process lives; elsewhere it is a named
    file in the temp directory, removed when the pool ends (a SIGKILL leaves that one)."""
    import tempfile
    proc_fd = Path(f"/proc/{os.getpid()}/fd")
    fd = path = None
    if proc_fd.is_dir():
        with contextlib.suppress(OSError, AttributeError):  # O_TMPFILE: Linux ≥ 3.11
            fd = os.open(tempfile.gettempdir(), os.O_TMPFILE | os.O_RDWR, 0o600)
    if fd is None:
        fd, path = tempfile.mkstemp(prefix="fingervib-pool-", suffix=".pkl")
        if proc_fd.is_dir():
            os.unlink(path)
            path = None
    try:
        yield fd, path or str(proc_fd / str(fd))
    finally:
        os.close(fd)
        if path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)


@contextlib.contextmanager
def worker_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()):
    """A spawn ``ProcessPoolExecutor`` of ``workers`` processes (see the module docstring)."""
    import multiprocessing as mp
    import pickle
    from concurrent.futures import ProcessPoolExecutor
    # The initializer's arguments (the model, ~100 MB) go through a file, pickled once, not
    # through each worker's start-up pipe: that write happens inside submit, with the
    # interrupts held (_signals_deferred), and took seconds; now a worker starts at once and
    # reads the file in its initializer, where terminate() reaches it. The file is unnamed
    # (_unnamed_file): a parent killed by SIGKILL left the ~100 MB pickle in /tmp (issue 24).
    with _unnamed_file() as (fd, args_file):
        with open(fd, "wb", closefd=False) as fh:
            pickle.dump(tuple(initargs), fh, protocol=pickle.HIGHEST_PROTOCOL)
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_init,
                                 initargs=(os.getpid(), initializer, args_file))
        try:
            yield _Pool(ex)
        except BaseException:
            stop_workers(ex)
            raise
        ex.shutdown(wait=True)


def _call(fn, args, kwargs):
    return fn(*args, **kwargs)


def run_in_child(fn: Callable[..., Any], *args, **kwargs) -> Any:
    """``fn(*args, **kwargs)`` in one spawned worker (result pickled back); Ctrl-C or SIGTERM
    in the parent terminates it at once."""
    with worker_pool(1) as ex:
        return ex.submit(_call, fn, args, kwargs).result()
