"""Test-wide settings, applied before any test module imports numpy or MKL.

- One BLAS thread: the tests run many small dense operations, which two OpenBLAS threads made
  10-50x slower on this 2-core machine.
- One MKL thread: PARDISO's threaded factorisation is not bit-reproducible from run to run, and
  the adaptive ROM build chooses its next samples from the solves; one thread makes every test
  run take the same path (measured: an adaptive path that differed between two runs).
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
