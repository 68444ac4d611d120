"""
Many runs of the compiled reference loop, spread over this machine's cores.

A batch is one :func:`rosmotor.sim.reference.trace` per run: the loop the nodes
and ``rosmotor reference`` run, with their floats. What is kept of each trace is
up to the caller's ``reduce(cfg, trace, **kw)`` (the sweeps keep their metrics,
:func:`rosmotor.analysis.metrics.trace_row`), computed where the run ran, so
only small results travel between processes. Every run carries its own
configuration and noise seed: how a batch is split changes no number.

:func:`run_chunk` is also the task a Dask worker runs
(:func:`rosmotor.graph.cluster.run_on`).
"""
import concurrent.futures
import multiprocessing
import time
from typing import Any, Callable, List, Optional, Sequence

from rosmotor.config import ticks
from rosmotor.core.jit import cache_root, jit_enabled
from rosmotor.errors import RosmotorError
from rosmotor.sim.reference import trace

#: Pieces per worker process a local batch is cut into (progress, and load balance).
PIECES_PER_JOB = 8


class BatchError(RosmotorError, ValueError):
    """
    A batch that cannot be run; the message says why.
    """


def run_chunk(cfgs: Sequence[dict], reduce: Callable[..., Any], kw: Optional[dict] = None
              ) -> List[Any]:
    """
    ``[reduce(cfg, trace(cfg), **kw) for cfg in cfgs]``.

    Parameters
    ----------
    cfgs : sequence of dict
        Validated configurations.
    reduce : callable
        ``reduce(cfg, trace, **kw)``: what is kept of a run. A module-level
        function (it is pickled by name for other processes).
    kw : dict, optional
        Keyword arguments of ``reduce``.

    Returns
    -------
    list
        One result per run, in order.
    """
    kw = kw or {}
    return [reduce(cfg, trace(cfg), **kw) for cfg in cfgs]


def pieces(n: int, parts: int) -> List[range]:
    """
    ``range(n)`` cut into at most ``parts`` consecutive pieces of nearly equal size.
    """
    parts = max(1, min(int(parts), n))
    bounds = [round(i * n / parts) for i in range(parts + 1)]
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def run_local(cfgs: Sequence[dict], reduce: Callable[..., Any], jobs: int = 1,
              progress: Optional[Callable[[int, int], None]] = None, **kw: Any) -> List[Any]:
    """
    :func:`run_chunk` over ``cfgs``, on ``jobs`` processes of this machine.

    Parameters
    ----------
    cfgs : sequence of dict
        Validated configurations.
    reduce : callable
        See :func:`run_chunk`.
    jobs : int
        Worker processes (1: in this process).
    progress : callable, optional
        ``progress(done, total)`` in run-ticks, as runs finish.
    **kw
        Keyword arguments of ``reduce``.

    Returns
    -------
    list
        One result per run, in the order of ``cfgs``.
    """
    cfgs = list(cfgs)
    if int(jobs) < 1:
        raise BatchError('jobs must be at least 1, not %r' % jobs)
    if not cfgs:
        return []
    lengths = [ticks(c) for c in cfgs]
    total, done = sum(lengths), 0
    jobs = min(int(jobs), len(cfgs))
    if jobs == 1:
        out = []
        last = time.monotonic()
        for cfg, n in zip(cfgs, lengths):
            out.append(reduce(cfg, trace(cfg), **kw))
            done += n
            if progress is not None and (time.monotonic() - last > 0.5 or done == total):
                last = time.monotonic()
                progress(done, total)
        return out
    parts = pieces(len(cfgs), jobs * PIECES_PER_JOB)
    if jit_enabled():
        cache_root()    # the workers inherit it: a cache that cannot be used is said once
    ctx = multiprocessing.get_context('fork')
    out = []
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx) as ex:
        futures = [ex.submit(run_chunk, [cfgs[i] for i in p], reduce, kw) for p in parts]
        for p, fut in zip(parts, futures):
            out += fut.result()
            done += sum(lengths[i] for i in p)
            if progress is not None:
                progress(done, total)
    return out
