"""numba loops that run on torch's threads: each compiled twice, threaded (its prange) and serial.

The CPU kernels of the labelers (``labeler.sc2pcr_cpu``, ``labeler.knn_cpu``), the sparse convolution's scatter
(``sparse.conv``) and its kernel maps' search (``sparse.kernel_map_cpu``) are ``Kernel``s. A process pinned to one
thread (a Ray actor, a ``--threads 1`` benchmark) calls the serial build and starts no OpenMP team: numba's OpenMP
pool binds torch's libgomp (one soname) and, at launch, sets torch's thread count to numba's, which is restored
after every threaded call.
"""

from __future__ import annotations

import threading
import types
from collections.abc import Callable

import numba
import numpy as np
import torch
from numba import njit

_MAX_THREADS = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
# OpenMP first (libgomp, as torch): numba would try an older system TBB first and warn that it is disabled
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]


def kernel_threads() -> int:
    """The threads a ``Kernel`` call runs on now: torch's, up to numba's limit."""
    return max(1, min(torch.get_num_threads(), _MAX_THREADS))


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
        threads = kernel_threads()
        if threads <= 1:
            self._serial(*args)
            return
        numba.set_num_threads(threads)
        self._parallel(*args)
        torch.set_num_threads(torch_threads)


class ScratchMemory:
    """Reusable memory for the kernels' large arrays, by name, grown as needed: SC2-PCR's (N, N) compatibilities
    (384 MB at N = 8000), SC's positive entries and the seeds' SC2 rows (``labeler.sc2pcr_cpu``), the kernel maps'
    neighbour tables (52 MB at 240k voxels, ``sparse.kernel_map_cpu``).

    Fresh arrays of that size fault in their pages on every call, and with transparent huge pages (numpy asks
    for them) the kernel may compact memory first. Measured at 2 threads, fresh against reused: SC2-PCR's fused
    pass 55-145 ms (up to 1.1 s on a first call) against 37; SC's positive entries (5 % of 8000 x 8000) 54-139
    against 30-48; the SC2 rows 76-318 against 63-99; SATR's kernel map over a batch of 8 KITTI-size pairs spent
    0.4 s of system time in page faults, none when reused. What a call computed into the memory is valid until
    the next call that takes the same name.
    """

    def __init__(self) -> None:
        self._memory: dict[str, np.ndarray] = {}

    def array(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """An array of ``shape`` and ``dtype`` over the memory kept under ``name``."""
        size = int(np.prod(shape))
        memory = self._memory.get(name)
        if memory is None or memory.dtype != dtype or memory.size < size:
            memory = self._memory[name] = np.empty(size, dtype=dtype)
        return memory[:size].reshape(shape)


_THREAD_SCRATCH = threading.local()


def thread_scratch() -> ScratchMemory:
    """This thread's ``ScratchMemory`` (one per thread, so that concurrent callers never share it)."""
    if not hasattr(_THREAD_SCRATCH, "memory"):
        _THREAD_SCRATCH.memory = ScratchMemory()
    memory: ScratchMemory = _THREAD_SCRATCH.memory
    return memory
