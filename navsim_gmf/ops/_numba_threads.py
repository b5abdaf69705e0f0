"""How many threads a numba kernel call may use, shared by every numba kernel module of ``ops``."""

from __future__ import annotations

from typing import Callable

import numba

# Elements per thread below which another thread costs more than it saves: one thread scans ~4
# elements per ns, so 2^20 elements are ~0.25 ms of work, well above the cost of waking a pool
# thread (~10-50 us) on an idle core.
MIN_ELEMENTS_PER_THREAD = 1 << 20


def threads_for(numel: int, torch_threads: int) -> int:
    """Threads one kernel call may use: at most torch's intra-op count and numba's pool, and one
    per MIN_ELEMENTS_PER_THREAD elements.

    Why follow torch: numba's pool ignores ``torch.set_num_threads``, which is how DataLoader
    workers, NAVSIM's ray workers and users limit a process's threads. A pool thread on a core
    another process keeps busy only runs when the scheduler gives it a slice, and the call waits for
    it: the batch-1 scan (2 x 4096 x 64) took 8 ms instead of 0.13 ms with the second core busy.
    """
    return max(1, min(numba.config.NUMBA_NUM_THREADS, torch_threads, numel // MIN_ELEMENTS_PER_THREAD))


def run_with_threads(n_threads: int, kernel, *args, restore_threads: Callable[[], None]) -> None:
    """``kernel(*args)`` with numba's thread count set to ``n_threads`` for this calling thread
    (numba's count is per calling thread), restored afterwards.

    ``restore_threads`` runs after numba's count is put back: under numba's OpenMP threading layer
    (the one picked next to torch's libgomp) ``numba.set_num_threads`` also sets OpenMP's count,
    which is torch's, so the caller re-applies torch's own setting there.
    """
    previous = numba.get_num_threads()
    if previous == n_threads:
        kernel(*args)
        return
    numba.set_num_threads(n_threads)
    try:
        kernel(*args)
    finally:
        numba.set_num_threads(previous)
        restore_threads()
