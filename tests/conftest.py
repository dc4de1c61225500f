"""Test-wide settings: single-threaded BLAS (idle BLAS threads steal the second core from numba)."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "2")
