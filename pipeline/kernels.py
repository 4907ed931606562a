"""numba loops that run on torch's threads: each compiled twice, threaded (its prange) and serial.

The CPU kernels of the labelers (``labeler.sc2pcr_cpu``, ``labeler.knn_cpu``), the sparse convolution's scatter
(``sparse.conv``) and its kernel maps' search (``sparse.kernel_map_cpu``) are ``Kernel``s. A process pinned to one
thread (a Ray actor, a ``--threads 1`` benchmark) calls the serial build and starts no OpenMP team: numba's OpenMP
pool binds torch's libgomp (one soname) and, at launch, sets torch's thread count to numba's, which is restored
after every threaded call.
"""

from __future__ import annotations

import types
from collections.abc import Callable

import numba
import torch
from numba import njit

_MAX_THREADS = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
# OpenMP first (libgomp, as torch): numba would try an older system TBB first and warn that it is disabled
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]


class Kernel:
    """A loop compiled over OpenMP threads and serially; called serially when torch has one thread.

    ``fastmath`` (True or a set of LLVM fast-math flags) lets LLVM vectorise reductions (max, sums); loops whose
    float results must match torch's arithmetic exactly leave it off.
    """

    def __init__(self, loop: Callable[..., None], fastmath: bool | set[str] = False) -> None:
        serial = types.FunctionType(loop.__code__, loop.__globals__, loop.__name__)
        serial.__qualname__ = f"{loop.__qualname__}_serial"  # numba's cache files are named by the qualname
        self._parallel = njit(parallel=True, cache=True, fastmath=fastmath)(loop)
        self._serial = njit(cache=True, fastmath=fastmath)(serial)

    def __call__(self, *args: object) -> None:
        torch_threads = torch.get_num_threads()
        threads = min(torch_threads, _MAX_THREADS)
        if threads <= 1:
            self._serial(*args)
            return
        numba.set_num_threads(threads)
        self._parallel(*args)
        torch.set_num_threads(torch_threads)
