"""Thread counts of the compiled kernels (OpenMP) and of PARDISO (MKL) in this process."""
from __future__ import annotations

import os


def limit_threads(n: int = 1) -> None:
    """Set the OpenMP (kernels) and MKL (PARDISO) thread counts of this process to ``n``.

    Measured on a shared 2-core machine: an FE N = 1 mode took 12 s with the default OpenMP threads under
    load and 1.0 s with one thread (busy-waiting threads).  Multi-start workers run one start per process.
    """
    import ctypes
    import ctypes.util

    os.environ["OMP_NUM_THREADS"] = str(n)
    os.environ["MKL_NUM_THREADS"] = str(n)
    for name in ("gomp", "iomp5"):
        path = ctypes.util.find_library(name)
        if path:
            try:
                ctypes.CDLL(path).omp_set_num_threads(ctypes.c_int(n))
            except (OSError, AttributeError):
                pass
    # MKL (PARDISO via pypardiso) reads MKL_NUM_THREADS when it loads; if it is loaded already, tell it
    candidates = [os.environ.get("PYPARDISO_MKL_RT", "")]
    try:
        with open("/proc/self/maps") as fh:
            candidates += sorted({line.split()[-1] for line in fh if "mkl_rt" in line})
    except OSError:
        pass
    for lib in candidates:
        if not lib:
            continue
        try:
            ctypes.CDLL(lib).MKL_Set_Num_Threads(ctypes.c_int(n))
            break
        except (OSError, AttributeError):
            continue


__all__ = ["limit_threads"]
