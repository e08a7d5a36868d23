"""Running the two per-cloud halves of a pair computation at the same time, one on each CPU core.

Most of FLAT's work is done once per cloud with no data passing between the clouds (preprocessing, the encoder,
the self-attention embeddings and blocks, each direction of cross-attention, the decoder and the patch attention).
On a CPU, PyTorch's intra-op threads lose time on these many small operations (measured: the network is slower
with two intra-op threads than with one on the 2-core machine, BENCHMARKS.md), while two clouds processed side by
side keep both cores busy: the operators release the GIL, so two Python threads run them truly in parallel.
:func:`intra_op_threads` sets PyTorch's own thread count for such a region.

:class:`PairRunner` is that switch. Sequential, it is a plain ``(fn(a), fn(b))``; parallel, the second call runs on
one worker thread while the caller runs the first, under the caller's grad / inference mode (both are
thread-local in PyTorch). The results are the same either way: only the order of independent work changes.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence, TypeVar

import torch

Result = TypeVar("Result")


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's total)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # platforms without affinity masks
        return os.cpu_count() or 1


class PairRunner:
    """``both(fn, args_a, args_b)`` = ``(fn(*args_a), fn(*args_b))``, concurrently when ``parallel``."""

    def __init__(self, parallel: bool = False) -> None:
        self.parallel = bool(parallel)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flat-pair") if self.parallel else None
        self._local = threading.local()

    def both(self, fn: Callable[..., Result], args_a: Sequence[Any], args_b: Sequence[Any]) -> tuple[Result, Result]:
        """The two calls' results, in order; an exception of either call is raised here. A ``both`` nested inside
        a call that already runs on the worker runs sequentially (the one worker cannot wait on itself)."""
        if self._pool is None or getattr(self._local, "on_worker", False):
            return fn(*args_a), fn(*args_b)
        grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

        def second() -> Result:
            self._local.on_worker = True
            with torch.inference_mode(inference), torch.set_grad_enabled(grad):
                return fn(*args_b)

        future = self._pool.submit(second)
        try:
            first = fn(*args_a)
        except BaseException:
            wait([future])  # never leave the worker running when the caller unwinds
            raise
        return first, future.result()

    def close(self) -> None:
        """Stop the worker thread (a closed runner runs sequentially)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
            self.parallel = False


@contextmanager
def intra_op_threads(count: int | None) -> Iterator[None]:
    """PyTorch's intra-op thread count set to ``count`` inside the block and restored after it (None: untouched).

    The count is process-wide in PyTorch: use it around work that owns the process's CPU, as a registration does.
    """
    if count is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(int(count))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


#: The runner used when a caller passes none: plain sequential calls.
SEQUENTIAL = PairRunner(parallel=False)
