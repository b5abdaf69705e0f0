"""Thread counts of the two CPU pools a GMF-Drive process uses (torch's and numba's)."""

from __future__ import annotations


def set_threads(threads: int) -> None:
    """Use ``threads`` threads in torch and numba (numba's parallel scan slows ~30x when two
    processes oversubscribe a machine's cores, so tools running processes side by side pin 1)."""
    import torch

    torch.set_num_threads(int(threads))
    try:
        import numba

        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
    except ImportError:  # the pillar and scan code fall back to numpy / torch
        pass
