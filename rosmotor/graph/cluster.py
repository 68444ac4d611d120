"""
Runs on a Dask cluster (SPEC section 8): the client, graph runs as tasks, bag transfer.

A graph run is one task. On its worker it leases a ROS domain, runs
``rosmotor launch`` (composed or multi-process) as a subprocess with
localhost-only discovery, and records the bag in a local temporary directory.
When the worker can write the client's output directory (a probe file the
client wrote there reads back with its token, and a file can be made next to
it), the finished bag is copied there; otherwise the bag directory comes
back to the client as a tar archive in memory and the client writes it. Should
the worker be killed, a janitor process (:mod:`rosmotor.graph.janitor`)
removes the run's temporary directory once the orphaned launch has ended. A
bag appears under its final name only once it is complete, so an interrupted
or failed run never leaves a partial bag where a finished one is expected.

Batch chunks of the sweeps go to the cluster as tasks of
:func:`rosmotor.sim.batch.run_chunk`; every run carries its own seed, so
the results do not depend on which worker runs which chunk.

Everything scheduling, transport and retrying is Dask's: futures,
``as_completed``, ``workers=`` restrictions and the scheduler's rescheduling of
the tasks of a worker that died. ``distributed`` is imported by the functions
that need it only.
"""
import io
import os
import shutil
import signal
import sys
import tarfile
import tempfile
import threading
import time
import uuid

from rosmotor import config as config_mod
from rosmotor.errors import RosmotorError
from rosmotor.graph import domains, processes

#: The environment variable Dask itself reads for the scheduler's address.
SCHEDULER_ENV = 'DASK_SCHEDULER_ADDRESS'
#: Seconds to wait for a scheduler before giving up.
CONNECT_TIMEOUT_S = 5.0
#: Log lines of a failed run shown on the client.
TAIL_LINES = 12
#: Seconds between progress reports of a running graph run.
REPORT_PERIOD_S = 1.0
#: Seconds a graph run gets to close its bag after a stop (Ctrl-C on the client).
STOP_TIMEOUT_S = 60.0
PROBE_PREFIX = '.rosmotor-probe-'


class ClusterError(RosmotorError):
    """
    The cluster cannot be used (no scheduler at the address, no workers); one line.
    """


class RunFailed(Exception):
    """
    A graph run that failed on a worker: its name, the worker and its last log lines.

    Raised on the worker and sent back to the client by Dask (so it pickles
    through its ``args``).
    """

    def __init__(self, name, worker, tail):
        super().__init__(name, worker, tail)
        self.name, self.worker, self.tail = name, worker, tail

    def __str__(self):
        return 'run %s failed on worker %s:\n%s' % (self.name, self.worker, self.tail)


class RunStopped(Exception):
    """
    A graph run stopped because the client asked all runs to stop.
    """


def scheduler_address(address=None):
    """
    The scheduler to use: ``address``, else ``$DASK_SCHEDULER_ADDRESS``, else None (local).
    """
    return address or os.environ.get(SCHEDULER_ENV) or None


def check_address(address):
    """
    Refuse a scheduler address that cannot name a scheduler (before any Client exists).

    A ``distributed.Client`` made on such an address fails in its constructor
    and then again, with a traceback and a 10 s wait, when it is collected.
    """
    from distributed.comm.addressing import parse_address, parse_host_port
    try:
        scheme, loc = parse_address(address)
        if scheme in ('tcp', 'tls', 'ws', 'wss'):
            _, port = parse_host_port(loc)
            if not 0 < int(port) < 65536:
                raise ValueError('port %s is out of range' % port)
        elif scheme not in ('inproc', 'ucx'):
            raise ValueError('unknown protocol %s://' % scheme)
    except (ValueError, TypeError) as e:
        raise ClusterError('scheduler %s: not a scheduler address (%s); expected '
                           'tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786' % (address, e)) from None


def connect(address, timeout=CONNECT_TIMEOUT_S):
    """
    A ``distributed.Client`` of the scheduler at ``address``.

    Raises
    ------
    ClusterError
        If no scheduler answers there within ``timeout`` seconds.
    """
    import logging
    from distributed import Client
    check_address(address)
    # A refused connection is reported here as one line, not logged by distributed too.
    # So is a scheduler lost later (ClusterLost): the logs stay quiet until close().
    quiet = [logging.getLogger(n) for n in _QUIET_LOGS]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.CRITICAL)
    try:
        client = Client(address, timeout='%gs' % timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        for lg, lev in zip(quiet, levels):
            lg.setLevel(lev)
        why = '' if isinstance(e, (OSError, TimeoutError)) else ' (%s)' % e
        raise ClusterError('scheduler %s: not reachable within %g s%s; start one with '
                           '`dask scheduler` or check --scheduler / %s'
                           % (address, timeout, why, SCHEDULER_ENV)) from None
    _quieted[id(client)] = list(zip(quiet, levels))
    return client


_QUIET_LOGS = ('distributed', 'distributed.client', 'distributed.comm.core',
               'distributed.core', 'distributed.comm.tcp', 'distributed.batched')
_quieted = {}


def local_client(workers):
    """
    A client of a cluster in this process: ``workers`` workers of one thread each.

    A graph run's work happens in its ``rosmotor launch`` subprocess, so the
    task threads only wait; in-process workers start in about a second (worker
    processes take two to three times as long) and talk over ``inproc://``,
    with no socket at all.
    """
    import logging
    from distributed import Client, LocalCluster
    domains.ensure_localhost()
    # The HTTP routes (health, metrics) of scheduler and workers: loopback, free ports.
    cluster = LocalCluster(n_workers=max(1, int(workers)), threads_per_worker=1,
                           processes=False, dashboard_address=None,
                           worker_dashboard_address='127.0.0.1:0',
                           scheduler_kwargs={'dashboard': False,
                                             'dashboard_address': '127.0.0.1:0'},
                           silence_logs=logging.ERROR)
    return Client(cluster, set_as_default=False)


def close(client):
    """
    Close ``client`` and, if it started one, its local cluster.
    """
    cluster = getattr(client, 'cluster', None)
    try:
        # A client whose scheduler went away closes at once instead of waiting for it.
        if _lost(client):
            client.close(timeout=1)
        else:
            client.close()
    except (OSError, TimeoutError):
        pass
    finally:
        for lg, lev in _quieted.pop(id(client), ()):
            lg.setLevel(lev)
    if cluster is not None:
        cluster.close()


def worker_threads(client):
    """
    The number of task threads of the cluster's workers (at least 1).

    Raises
    ------
    ClusterError
        If the scheduler has no worker.
    """
    info = client.scheduler_info()['workers']
    if not info:
        raise ClusterError('scheduler %s: has no workers; start some with `dask worker %s`'
                           % (client.scheduler.address, client.scheduler.address))
    return max(1, sum(int(w.get('nthreads', 1)) for w in info.values()))


# --- batch chunks ------------------------------------------------------------------------

def _lost(client):
    # The scheduler has gone away: the client no longer runs (it reconnects, or closed).
    return getattr(client, 'status', 'running') != 'running'


def run_on(client, cfgs, reduce, chunks=None, progress=None, **kw):
    """
    :func:`rosmotor.sim.batch.run_chunk` over ``cfgs``, in chunks, as tasks on the cluster.

    Parameters
    ----------
    client : distributed.Client
    cfgs : list of dict
        Configurations.
    reduce : callable
        What is kept of each run (see :func:`rosmotor.sim.batch.run_chunk`).
    chunks : int, optional
        Number of chunks (default: one per worker thread).
    progress : callable, optional
        ``progress(done, total)`` in run-ticks, advanced as chunks finish.
    **kw
        Keyword arguments of ``reduce``.

    Returns
    -------
    list
        One result per run, in the order of ``cfgs``.

    Raises
    ------
    ClusterLost
        If the scheduler goes away before every chunk is back; it holds the
        results that came back (``done``: one per run, None for the others).
    """
    from distributed import as_completed
    from rosmotor.sim.batch import pieces, run_chunk
    cfgs = list(cfgs)
    parts = pieces(len(cfgs), chunks or worker_threads(client))
    lengths = [config_mod.ticks(c) for c in cfgs]
    total = sum(lengths)
    address = _address(client)
    futures = [client.submit(run_chunk, [cfgs[i] for i in p], reduce, kw, pure=False,
                             retries=1) for p in parts]
    which = {f.key: p for f, p in zip(futures, parts)}
    out = [None] * len(cfgs)
    finished = 0
    try:
        for fut in as_completed(futures, loop=client.loop):
            if fut.status == 'error' and not _lost(client):
                e = fut.exception()
                raise ClusterError('scheduler %s: a batch chunk failed on a worker (%s: %s)'
                                   % (address, type(e).__name__,
                                      (str(e) or '-').splitlines()[0])) from None
            try:
                res = fut.result()
            except Exception:
                # Cancelled by a scheduler that went away, or its connection broke.
                raise ClusterLost(address, 'sweep', finished, len(cfgs), out) from None
            p = which[fut.key]
            for i, r in zip(p, res):
                out[i] = r
            finished += len(p)
            if progress is not None:
                progress(sum(lengths[i] for i, r in enumerate(out) if r is not None), total)
    except (OSError, TimeoutError) as e:
        raise ClusterLost(address, 'sweep', finished, len(cfgs), out) from e
    finally:
        if not _lost(client):
            client.cancel(futures)
    return out


def _address(client):
    try:
        return client.scheduler.address
    except AttributeError:
        return '?'


class ClusterLost(ClusterError):
    """
    The scheduler went away mid-run; ``done`` holds what finished before (None: not run).
    """

    def __init__(self, address, what, finished, total, done):
        super().__init__('scheduler %s: lost mid-%s; %s of %d run(s) had finished'
                         % (address, what, finished or 'none', total))
        self.address, self.finished, self.total, self.done = address, finished, total, done


# --- graph runs ----------------------------------------------------------------------------

def _probe_ok(probe):
    """
    Whether this worker can write the client's output directory.

    The probe file must read back with its token (the same directory, not one
    of the same name elsewhere), and a file must be creatable next to it (a
    directory mounted read-only here reads fine but takes nothing).
    """
    if not probe:
        return False
    path, token = probe
    try:
        with open(path, encoding='utf-8') as f:
            if f.read() != token:
                return False
        test = os.path.join(os.path.dirname(path), '%sw-%s' % (PROBE_PREFIX, uuid.uuid4().hex))
        fd = os.open(test, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, token.encode())
        finally:
            os.close(fd)
            os.remove(test)
        return True
    except OSError:
        return False


def write_probe(out_dir):
    """
    Write a probe file into ``out_dir``; returns ``(path, token)`` for :func:`graph_run`.
    """
    token = uuid.uuid4().hex
    path = os.path.join(out_dir, PROBE_PREFIX + token)
    with open(path, 'w', encoding='utf-8') as f:
        f.write(token)
    return path, token


def _tar_bytes(path):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode='w') as tar:
        tar.add(path, arcname=os.path.basename(path))
    return buf.getvalue()


def _publish(dest, final):
    # Complete copy under a hidden name first, then one rename: no partial bag at `final`.
    hidden = '.%s.part-%s' % (os.path.basename(final), uuid.uuid4().hex[:8])
    tmp = os.path.join(os.path.dirname(final), hidden)
    try:
        dest(tmp)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _this_worker():
    try:
        from distributed import get_worker
        return get_worker()
    except (ImportError, ValueError):
        return None


def graph_run(name, cfg, composed, out_dir, probe=None, stop=None, topic=None):
    """
    The task of one graph run: ``rosmotor launch`` on this worker, in a domain leased here.

    Parameters
    ----------
    name : str
        Run name; the bag is ``out_dir/<name>``.
    cfg : dict
        Its full, validated configuration.
    composed : bool
        All nodes in one process (else one process per node).
    out_dir : str
        The client's output directory.
    probe : tuple, optional
        ``(path, token)`` of the client's probe file: if this worker reads it,
        the bag is written to ``out_dir`` here, otherwise it is returned.
    stop : str, optional
        Name of a ``distributed.Event``; once set, the run is stopped (its
        launch closes the bag) and :class:`RunStopped` is raised.
    topic : str, optional
        Event topic for progress reports ``(name, ticks, total, worker)``.

    Returns
    -------
    dict
        ``name``, ``worker``, ``domain``, ``wall``, ``last_line``, and either
        ``written`` (the bag's path, written by this worker) or ``tar`` (the
        bag directory as tar bytes).

    Raises
    ------
    RunFailed
        If the launch failed; with the worker and the last lines of its log.
    """
    worker = _this_worker()
    where = worker.address if worker is not None else 'local'
    event = None
    if stop is not None and worker is not None:
        from distributed import Event
        event = Event(stop, client=worker.client)
    if event is not None and event.is_set():
        raise RunStopped('run %s not started: the client stopped the grid' % name)
    total = config_mod.ticks(cfg)

    def report(ticks):
        if topic is not None and worker is not None:
            worker.log_event(topic, {'run': name, 'ticks': ticks, 'total': total,
                                     'worker': where})

    env = domains.child_env(base=os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = domains.LOCALHOST
    held = domains.lease()
    env['ROS_DOMAIN_ID'] = str(held.domain_id)
    work = tempfile.mkdtemp(prefix='rosmotor-grid-')
    t0 = time.monotonic()
    janitor = None
    try:
        cfg_file = os.path.join(work, 'run.yaml')
        with open(cfg_file, 'w', encoding='utf-8') as f:
            f.write(config_mod.to_params_yaml(cfg))
        bag = os.path.join(work, name)
        log = os.path.join(work, 'launch.log')
        cmd = [processes.rosmotor_exe(), 'launch', '--config', cfg_file, '--bag', bag, '--quiet']
        if composed:
            cmd.append('--composed')
        report(0)
        child = processes.start(name, cmd, env, log=log)
        janitor = _janitor(work, child.pid)
        last, last_report, stopped = 0, time.monotonic(), False
        try:
            while not child.gone():
                time.sleep(0.1)
                if time.monotonic() - last_report < REPORT_PERIOD_S:
                    continue
                last_report = time.monotonic()
                if event is not None and event.is_set():
                    stopped = True
                    break
                ticks = next((t for pid, _, _, t in domains.active_runs() if pid == child.pid),
                             last)
                if ticks != last:
                    last = ticks
                    report(ticks)
        finally:
            if not child.gone():
                processes.stop([child], signal.SIGINT, STOP_TIMEOUT_S)
        if stopped:
            raise RunStopped('run %s stopped on worker %s' % (name, where))
        if child.returncode != 0:
            raise RunFailed(name, where, processes.tail_file(log, TAIL_LINES)
                            or '    (no output; exit code %s)' % child.returncode)
        report(total)
        result = {'name': name, 'worker': where, 'domain': held.domain_id,
                  'wall': time.monotonic() - t0, 'last_line': child.tail(1).strip()}
        final = os.path.join(out_dir, name)
        if _probe_ok(probe):
            try:
                _publish(lambda tmp: shutil.copytree(bag, tmp), final)
                result['written'] = final
            except OSError:
                # Writable at the probe, not now (a full or remounted disk): send it back.
                result['tar'] = _tar_bytes(bag)
        else:
            result['tar'] = _tar_bytes(bag)
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if janitor is not None:
            janitor.kill()
            janitor.wait()
        held.release()


def _janitor(work, launch_pid):
    # Removes `work` should this worker be killed before it can (rosmotor.graph.janitor).
    import subprocess
    try:
        return subprocess.Popen([sys.executable, '-m', 'rosmotor.graph.janitor', work,
                                 str(os.getpid()), str(launch_pid)],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
    except OSError:
        return None


def write_returned(result, out_dir):
    """
    Write a bag that came back as tar bytes to ``out_dir/<name>``; returns its path.
    """
    final = os.path.join(out_dir, result['name'])

    def extract(tmp):
        os.makedirs(tmp)
        with tarfile.open(fileobj=io.BytesIO(result['tar']), mode='r') as tar:
            tar.extractall(tmp, filter='data')
        inner = os.path.join(tmp, result['name'])
        for n in os.listdir(inner):
            os.rename(os.path.join(inner, n), os.path.join(tmp, n))
        os.rmdir(inner)

    _publish(extract, final)
    return final


class _Display:
    """
    One progress display of all runs on the client (ticks summed over runs).
    """

    def __init__(self, runs, stream, quiet):
        from rosmotor.progress import TickProgress
        self.total = {name: config_mod.ticks(cfg) for name, cfg, _ in runs}
        self.done = dict.fromkeys(self.total, 0)
        self.stream, self.quiet = stream, quiet
        self.lock = threading.Lock()
        dt = runs[0][1]['sim_clock']['dt'] if runs else 1e-3
        self.bar = None if quiet else TickProgress(stream, dt=dt, label='grid')

    def ticks(self, name, ticks):
        with self.lock:
            if name in self.done and not self.bar_closed():
                self.done[name] = max(self.done[name], min(ticks, self.total[name]))
                self.bar(sum(self.done.values()), sum(self.total.values()))

    def bar_closed(self):
        return self.bar is None or self.bar.closed

    def say(self, text):
        with self.lock:
            bar = getattr(self.bar, '_bar', None)
            if bar is not None:
                bar.write(text, file=self.stream)
            else:
                self.stream.write(text + '\n')
                self.stream.flush()

    def close(self):
        with self.lock:
            if not self.bar_closed():
                self.bar(sum(self.done.values()), sum(self.total.values()), final=True)


def run_graphs(client, runs, out_dir, stream=None, quiet=False):
    """
    Run graph runs on the cluster; each bag lands in ``out_dir/<name>``.

    Every run is a task (:func:`graph_run`). A run whose task fails is
    submitted once more, restricted to the other workers when there are any;
    a run whose worker dies is rescheduled by the scheduler. Runs never wait
    for one another (``as_completed``). Ctrl-C (KeyboardInterrupt) stops the
    running runs, cancels the rest and re-raises; finished bags stay.

    Parameters
    ----------
    client : distributed.Client
    runs : list of tuple
        ``(name, cfg, composed)``.
    out_dir : str
        Output directory (created).
    stream : file, optional
        Where progress and messages go (default stderr).
    quiet : bool
        No progress display (messages still go to ``stream``).

    Returns
    -------
    bags : dict
        Run name -> bag path, for the runs that finished.
    failed : dict
        Run name -> the failure text, for runs that failed twice.
    """
    from distributed import as_completed, Event
    stream = stream if stream is not None else sys.stderr
    os.makedirs(out_dir, exist_ok=True)
    out_dir = os.path.abspath(out_dir)
    worker_threads(client)   # refuses a cluster without workers
    probe = write_probe(out_dir)
    tag = uuid.uuid4().hex[:12]
    stop_name, topic = 'rosmotor-stop-%s' % tag, 'rosmotor-progress-%s' % tag
    stop = Event(stop_name, client=client)
    show = _Display(runs, stream, quiet)
    started = {}

    def on_event(event):
        _, msg = event
        if msg['ticks'] == 0 and started.get(msg['run']) != msg['worker']:
            started[msg['run']] = msg['worker']
            show.say('grid: run %s started on %s' % (msg['run'], msg['worker']))
        show.ticks(msg['run'], msg['ticks'])

    client.subscribe_topic(topic, on_event)
    by_name = {name: (cfg, composed) for name, cfg, composed in runs}

    def submit(name, attempt, workers=None):
        cfg, composed = by_name[name]
        fut = client.submit(graph_run, name, cfg, composed, out_dir, probe, stop_name, topic,
                            key='rosmotor-run-%s-%s-%d' % (name, tag, attempt), pure=False,
                            workers=workers, allow_other_workers=False)
        names[fut.key] = (name, attempt)
        return fut

    names = {}
    futures = [submit(name, 1) for name, _, _ in runs]
    bags, failed = {}, {}
    ac = as_completed(futures, loop=client.loop)
    try:
        for fut in ac:
            name, attempt = names[fut.key]
            if fut.status == 'finished':
                res = fut.result()
                path = res['written'] if 'written' in res else write_returned(res, out_dir)
                bags[name] = path
                show.ticks(name, show.total[name])
                show.say('grid: run %s done on %s in %.0f s%s' % (
                    name, res['worker'], res['wall'],
                    '' if 'written' in res else ' (bag sent back)'))
                continue
            if _lost(client) or fut.status == 'cancelled':
                # The scheduler went away: no retry can run; the bags written stay.
                raise _grid_lost(client, runs, out_dir, bags)
            err = fut.exception()
            where = getattr(err, 'worker', None) or getattr(err, 'last_worker', None)
            where = getattr(where, 'address', where)
            text = str(err) if isinstance(err, RunFailed) else 'run %s failed on %s: %s' % (
                name, where or 'a worker', (str(err) or type(err).__name__).splitlines()[0])
            if attempt == 1:
                others = [w for w in client.scheduler_info().get('workers', {})
                          if w != where]
                show.say('grid: %s\ngrid: run %s retried%s' % (
                    text, name, ' on another worker' if others else ''))
                ac.add(submit(name, 2, others or None))
            else:
                failed[name] = text
                show.say('grid: %s\ngrid: run %s failed twice; giving up on it' % (text, name))
    except KeyboardInterrupt:
        show.say('grid: interrupted; stopping the running runs (finished bags stay)')
        stop.set()
        try:
            _drain(ac.futures, names, out_dir, bags)
        finally:
            client.cancel(list(ac.futures))
        raise
    except (OSError, TimeoutError):
        # The client's connection to the scheduler broke (distributed's CommClosedError).
        raise _grid_lost(client, runs, out_dir, bags) from None
    finally:
        show.close()
        if not _lost(client):
            try:
                client.unsubscribe_topic(topic)
            except (OSError, TimeoutError):
                pass
        try:
            os.remove(probe[0])
        except OSError:
            pass
    return bags, failed


def _grid_lost(client, runs, out_dir, bags):
    # Every bag under its final name is complete (published by one rename), including those
    # a worker wrote whose task's end the client had not heard of yet.
    done = dict(bags)
    for name, _, _ in runs:
        path = os.path.join(out_dir, name)
        if name not in done and os.path.isdir(path):
            done[name] = path
    return ClusterLost(_address(client), 'grid', len(done), len(runs), done)


def _drain(futures, names, out_dir, bags):
    # After a stop: every task ends soon (queued ones at once); keep what finished meanwhile.
    deadline = time.monotonic() + STOP_TIMEOUT_S + 10.0
    for fut in list(futures):
        while fut.status == 'pending' and time.monotonic() < deadline:
            time.sleep(0.1)
        if fut.status == 'finished':
            res = fut.result()
            name = names[fut.key][0]
            if name not in bags:
                bags[name] = res['written'] if 'written' in res else write_returned(res,
                                                                                    out_dir)
