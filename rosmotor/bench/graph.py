"""
The product graph (:class:`rosmotor.graph.launch.Graph`), timed from its progress.

A background thread samples the recorder's progress (ticks written to the
bag) and the resident memory of every node process while the graph runs; the
steady tick rate is taken after the first tenth of the run, so start-up and
discovery are reported apart.
"""
import io
import os
import shutil
import sys
import tempfile
import time

from rosmotor.bench import procs


def run(duration, composed, commands=None, overrides=(), live=None):
    """
    Run the paper scenario through the graph for ``duration`` simulated seconds.

    Parameters
    ----------
    duration : float
        Simulated seconds.
    composed : bool
        All nodes in one process (else one process per node).
    commands : dict, optional
        Passed to :class:`rosmotor.graph.launch.Graph` (e.g. to run under a profiler).
    overrides : sequence of (str, object)
        Further configuration settings.
    live : tuple of (str, int), optional
        Serve the run in a live view at this address (``launch --live``).

    Returns
    -------
    dict
        ``ticks``, ``wall`` (start of the first process to the end of the
        last), ``steady_ticks_per_s``, ``halves`` (ticks/s over the first and
        the second half of the run), ``startup_s`` (wall minus the ticks at
        the steady rate), ``processes``, ``peak_rss_mb`` (per process) and
        ``peak_rss_total_mb``.
    """
    from rosmotor import config as config_mod
    from rosmotor.graph.launch import Graph
    cfg = config_mod.load(None, [('sim_clock.duration', float(duration))] + list(overrides))
    tmp = tempfile.mkdtemp(prefix='rosmotor-bench-')
    g = None
    try:
        with procs.leased_env() as (_, domain):
            g = Graph(cfg, os.path.join(tmp, 'bag'), composed=composed, commands=commands,
                      stream=io.StringIO(), domain=domain, live=live)
            samples = []

            def progress():
                if getattr(g, 'progress_file', None):
                    samples.append((time.monotonic(), g._progress()))
            sampler = procs.MemorySampler(lambda: {k: p.pid for k, p in g.procs.items()},
                                          on_sample=progress)
            t0 = time.monotonic()
            with sampler:
                code = g.run(show_progress=False)
            wall = time.monotonic() - t0
        live_info = g.live_summary()
        if code != 0:
            raise procs.BenchError('graph (%s) failed with exit code %d: %s\n%s' % (
                'composed' if composed else 'multi-process', code, ', '.join(g.failed),
                '\n'.join(g.tail(n) for n in g.failed)))
    finally:
        if g is not None:
            g.cleanup()
        shutil.rmtree(tmp, ignore_errors=True)
    n = g.n
    rate = steady_rate(samples, n)
    half = [(t, k) for t, k in samples if k <= 0.55 * n] or samples[:1]
    halves = (steady_rate(half, max(half[-1][1], 1)),
              steady_rate([(t, k) for t, k in samples if k >= half[-1][1]], n, skip=0.0))
    return {'ticks': n, 'wall': wall, 'steady_ticks_per_s': rate, 'halves': halves,
            'startup_s': max(0.0, wall - n / rate), 'processes': len(g.procs),
            'peak_rss_mb': {k: v / 1024.0 for k, v in sampler.peak_kb.items()},
            'peak_rss_total_mb': sum(sampler.peak_kb.values()) / 1024.0, 'live': live_info}


def steady_rate(samples, n, skip=0.1):
    """
    Ticks per second between the first sample past ``skip * n`` ticks and the end.

    ``samples`` are ``(time, ticks)`` pairs in time order.
    """
    first = next(((t, k) for t, k in samples if k >= skip * n), None)
    last = next(((t, k) for t, k in samples if k >= n), None)
    if last is None and samples:
        last = samples[-1]
    if first is None or last is None or last[0] <= first[0]:
        raise procs.BenchError('graph: too few progress samples to time the run '
                               '(%d samples); run it longer' % len(samples))
    return (last[1] - first[1]) / (last[0] - first[0])


def profile(duration, out_path):
    """
    Run the composed graph under cProfile; the statistics go to ``out_path``.

    Returns
    -------
    dict
        As :func:`run` (rates are those of the profiled run, slower than a plain run).
    """
    cmd = [sys.executable, '-m', 'cProfile', '-o', out_path, '-m', 'rosmotor.nodes.composed']
    return run(duration, True, commands={'composed': cmd})
