"""
Child processes of the benchmarks (:mod:`rosmotor.graph.processes`), on leased domains.

Also samples the resident memory of running children from ``/proc``.
"""
import contextlib
import os
import threading
import time

from rosmotor.errors import RosmotorError
from rosmotor.graph import domains, processes


class BenchError(RosmotorError):
    """
    A benchmark could not be measured; the message says which and why.
    """


def read_status(pid):
    """
    ``(VmRSS, VmHWM)`` of a process in kB, or None once it has gone.
    """
    try:
        with open('/proc/%d/status' % pid) as f:
            text = f.read()
    except OSError:
        return None
    vals = {}
    for line in text.splitlines():
        key, _, rest = line.partition(':')
        if key in ('VmRSS', 'VmHWM'):
            vals[key] = int(rest.split()[0])
    if 'VmHWM' not in vals:
        return None  # a zombie has no memory left to report
    return vals.get('VmRSS', 0), vals['VmHWM']


class MemorySampler:
    """
    Peak resident memory of processes, sampled in a background thread.

    Parameters
    ----------
    pids : callable
        Returns ``{label: pid}`` of the processes to watch right now.
    period : float
        Seconds between samples.
    on_sample : callable, optional
        Called on every sample (the thread's clock tick) with no argument.
    """

    def __init__(self, pids, period=0.05, on_sample=None):
        self.pids, self.period, self.on_sample = pids, period, on_sample
        self.peak_kb = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.period)

    def sample(self):
        """
        Take one sample of every watched process.
        """
        try:
            items = list(self.pids().items())
        except RuntimeError:  # the dict changed while being copied; next sample
            items = []
        for label, pid in items:
            st = read_status(pid)
            if st is not None:
                self.peak_kb[label] = max(self.peak_kb.get(label, 0), st[0], st[1])
        if self.on_sample is not None:
            self.on_sample()

    def __enter__(self):
        """
        Start sampling.
        """
        self._thread.start()
        return self

    def __exit__(self, *exc):
        """
        Stop sampling (the last sample is taken before).
        """
        self._stop.set()
        self._thread.join(timeout=5.0)


@contextlib.contextmanager
def leased_env():
    """
    A child environment on a ROS_DOMAIN_ID held for the block, localhost-only.
    """
    held = domains.lease(exclude=_env_domain())
    try:
        env = domains.child_env(held.domain_id)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = domains.LOCALHOST
        yield env, held.domain_id
    finally:
        held.release()


def _env_domain():
    try:
        return (int(os.environ['ROS_DOMAIN_ID']),)
    except (KeyError, ValueError):
        return ()


def start(cmd, env, log_path):
    """
    Start ``cmd`` in its own session with output to ``log_path``.
    """
    return processes.start(os.path.basename(cmd[0]), cmd, env, log=log_path)


def wait_all(procs, timeout, what):
    """
    Wait for every process of ``{label: Child}`` to exit within ``timeout`` s.

    Raises
    ------
    BenchError
        On a timeout (all are then stopped) or a non-zero exit, naming the process.
    """
    deadline = time.monotonic() + timeout
    try:
        for label, p in procs.items():
            if not p.wait(max(deadline - time.monotonic(), 0.01)):
                raise BenchError('%s: %s did not finish within %.0f s' % (what, label, timeout))
    finally:
        processes.stop(procs.values(), timeout=5.0)
    bad = ['%s (exit %d)' % (label, p.returncode) for label, p in procs.items()
           if p.returncode != 0]
    if bad:
        raise BenchError('%s: %s failed' % (what, ', '.join(bad)))


tail = processes.tail_file
