"""CPU threads for the trainer's process: torch's intra-op threads and numpy's BLAS threads."""

from __future__ import annotations

_blas_limit = None


def limit_threads(threads: int) -> None:
    """torch intra-op threads and numpy's BLAS threads, for this process.

    The rollout's matrices are tiny; with OpenBLAS's default of one thread per core every
    batched matmul pays a thread hand-off: limiting BLAS to one thread made an actor-critic
    run 23% faster here (40.7 -> 31.5 s, benchmarks/RESULTS.md).
    """
    global _blas_limit
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    _blas_limit = threadpool_limits(limits=threads, user_api="blas")
