"""Sweeps and grids on a real Dask cluster (scheduler and workers on 127.0.0.1)."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from graphutil import assert_same_bag, rosmotor

BIN_DIR = os.path.dirname(sys.executable)
GRID = """\
- observer: ii_observer
  duration: %(d1)s
- name: sm-noisy
  observer: sm_observer
  noise: 3.0e-4
  seed: 2
  duration: %(d2)s
"""


def _env():
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_DOMAIN_ID', None)   # every graph run leases a domain of its own
    env.pop('DASK_SCHEDULER_ADDRESS', None)
    return env


def _wait(cond, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError('%s: not within %.0f s' % (what, timeout))


class Cluster:
    """A dask scheduler and workers started from this environment, ended by PID."""

    def __init__(self, root):
        os.makedirs(root, exist_ok=True)
        self.root, self.procs, self.workers = root, [], []
        sched_file = os.path.join(root, 'scheduler.json')
        self.procs.append(self._start('scheduler', [
            'scheduler', '--host', '127.0.0.1', '--port', '0', '--no-dashboard',
            '--dashboard-address', '127.0.0.1:0',
            '--scheduler-file', sched_file]))
        _wait(lambda: os.path.exists(sched_file) and os.path.getsize(sched_file), 60,
              'scheduler file')
        with open(sched_file) as f:
            self.address = json.load(f)['address']

    def _start(self, name, args, wrap=()):
        log = open(os.path.join(self.root, name + '.log'), 'wb')
        p = subprocess.Popen(list(wrap) + [os.path.join(BIN_DIR, 'dask')] + args, env=_env(),
                             cwd=self.root,
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True)
        log.close()
        return p

    def add_worker(self, wrap=(), preload=None):
        """
        Start one more worker (under the command ``wrap``, with the ``--preload`` file
        ``preload``); its Popen once it has joined.
        """
        n = len(self.workers) + 1
        p = self._start('worker%d' % n, [
            'worker', self.address, '--host', '127.0.0.1', '--no-dashboard', '--no-nanny',
            '--nworkers', '1', '--nthreads', '1', '--name', 'w%d-%d' % (n, os.getpid())]
            + (['--preload', str(preload)] if preload else []), wrap)
        self.procs.append(p)
        self.workers.append(p)
        _wait(lambda: self.n_workers() >= len([w for w in self.workers if w.poll() is None]),
              90, 'worker %d joining' % n)
        return p

    def n_workers(self):
        from distributed import Client
        with Client(self.address, timeout='10s') as c:
            return len(c.scheduler_info()['workers'])

    def tasks_done(self):
        """How many tasks the scheduler holds finished (in memory)."""
        from distributed import Client
        with Client(self.address, timeout='10s') as c:
            return c.run_on_scheduler(lambda dask_scheduler: sum(
                ts.state == 'memory' for ts in dask_scheduler.tasks.values()))

    def kill_scheduler(self):
        """SIGKILL the scheduler, as a crash or an OOM kill would end it."""
        self.procs[0].kill()
        self.procs[0].wait(10)

    def close(self):
        # Workers first, each gone before the scheduler is (a worker's client would
        # otherwise keep reconnecting to the closed scheduler).
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)


@pytest.fixture(scope='module')
def cluster(tmp_path_factory):
    c = Cluster(str(tmp_path_factory.mktemp('dask')))
    try:
        c.add_worker()
        c.add_worker()
        yield c
    finally:
        c.close()


def _sweep_rows(out):
    with open(os.path.join(out, 'sweep.json')) as f:
        res = json.load(f)
    return res['runs'], res['table'], res['window']


@pytest.mark.timeout(240)
def test_sweep_on_cluster_equals_local_sweep(cluster, tmp_path):
    """The batch chunks run on two workers; sweep.json rows equal the local run's."""
    args = ['sweep', '--param', 'ii_observer.k1', '--values', '1,50,3000', '--noise', '3e-4',
            '--seeds', '2', '--duration', '0.5', '--quiet']
    rosmotor(args + ['--out', str(tmp_path / 'local'), '--jobs', '1'], _env())
    r = rosmotor(args + ['--out', str(tmp_path / 'cl'), '--scheduler', cluster.address,
                         '--jobs', '3'], _env())
    assert 'sweep: 6 runs' in r.stdout
    local, remote = _sweep_rows(tmp_path / 'local'), _sweep_rows(tmp_path / 'cl')
    assert len(local[0]) == 6
    assert [t['diverged'] for t in remote[1]] == [0, 0, 2]
    assert remote == local
    with open(tmp_path / 'cl' / 'sweep.json') as f:
        assert json.load(f)['stats']['jobs'] == 3


def _bag_files(bag):
    return {n: open(os.path.join(bag, n), 'rb').read() for n in sorted(os.listdir(bag))}


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_grid_on_cluster_equals_local_grid(cluster, tmp_path):
    """A two-run grid (I&I, SM) on two workers equals the local pool's, bag for bag."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text(GRID % {'d1': 1, 'd2': 1})
    rosmotor(['grid', str(grid), '--out', str(tmp_path / 'local'), '--quiet'], _env())
    r = rosmotor(['grid', str(grid), '--out', str(tmp_path / 'cl'), '--quiet',
                  '--scheduler', cluster.address], _env())
    names = ['01-ii_observer-noise0-seed0', 'sm-noisy']
    for out in ('local', 'cl'):
        assert sorted(n for n in os.listdir(tmp_path / out) if not n.startswith('.')) == \
            sorted(names + ['report'])
        assert (tmp_path / out / 'report' / 'report.md').stat().st_size > 0
    assert 'report %s' % (tmp_path / 'cl' / 'report' / 'report.md') in r.stdout
    workers = {line.rsplit(' on ', 1)[1] for line in r.stderr.splitlines()
               if ' started on ' in line}
    assert all(w.startswith('tcp://127.0.0.1:') for w in workers), r.stderr
    for n in names:
        assert_same_bag(str(tmp_path / 'local' / n), str(tmp_path / 'cl' / n))
        assert _bag_files(tmp_path / 'local' / n) == _bag_files(tmp_path / 'cl' / n), n


def _launch_of(worker_pids, min_ticks, name):
    # The running launch of run `name` (its run marker) whose parent is one of the workers.
    from rosmotor.graph.domains import active_runs
    for pid, _, bag, ticks in active_runs():
        try:
            with open('/proc/%d/stat' % pid) as f:
                ppid = int(f.read().rsplit(')', 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid in worker_pids and ticks >= min_ticks and os.path.basename(bag) == name:
            return pid, ppid, bag
    return None


@pytest.mark.graph
@pytest.mark.timeout(420)
def test_worker_killed_mid_grid_run_is_retried(cluster, tmp_path):
    """SIGKILL the worker running a graph run: it runs again elsewhere, the grid completes."""
    from rosmotor.wire.bag import bag_holds
    cluster.add_worker()   # so that two workers remain
    grid = tmp_path / 'grid.yaml'
    grid.write_text(GRID % {'d1': 1, 'd2': 8})
    env = _env()
    p = subprocess.Popen([os.path.join(BIN_DIR, 'rosmotor'), 'grid', str(grid), '--out',
                          str(tmp_path / 'cl'), '--quiet', '--scheduler', cluster.address],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        pids = {w.pid for w in cluster.workers if w.poll() is None}
        launch, worker, staged = _wait(lambda: _launch_of(pids, 300, 'sm-noisy'), 180,
                                       'sm-noisy running')
        victim = next(w for w in cluster.workers if w.pid == worker)
        os.kill(worker, signal.SIGKILL)
        victim.wait(10)
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    assert p.returncode == 0, err
    # The launch of the dead worker stops by itself (SIGTERM on its parent's death), and
    # its work directory, with the bag it held, goes too.
    _wait(lambda: not os.path.exists('/proc/%d' % launch), 60, 'orphaned launch ending')
    _wait(lambda: not os.path.exists(os.path.dirname(staged)), 60,
          "the killed worker's work directory removed")
    starts = [line for line in err.splitlines() if 'run sm-noisy started on' in line]
    assert len(starts) == 2, err
    assert starts[0].rsplit(' ', 1)[1] != starts[1].rsplit(' ', 1)[1]
    for name, ticks in (('01-ii_observer-noise0-seed0', 1000), ('sm-noisy', 8000)):
        closed, n = bag_holds(str(tmp_path / 'cl' / name), ['ii_observer', 'sm_observer'])
        assert closed and n == ticks, (name, closed, n)
    assert not [n for n in os.listdir(tmp_path / 'cl') if n.startswith('.')]


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


@pytest.mark.timeout(60)
@pytest.mark.parametrize('command', ['grid', 'sweep'])
def test_no_scheduler_is_one_line_within_seconds(tmp_path, command):
    """An address where no scheduler listens: one line, non-zero exit, no traceback."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text(GRID % {'d1': 1, 'd2': 1})
    args = (['grid', str(grid)] if command == 'grid' else
            ['sweep', '--param', 'ii_observer.k1', '--values', '1,2', '--duration', '0.5'])
    env = _env()
    env['DASK_SCHEDULER_ADDRESS'] = 'tcp://127.0.0.1:%d' % _free_port()
    t0 = time.monotonic()
    r = rosmotor(args + ['--out', str(tmp_path / 'out')], env, timeout=50, check=False)
    assert time.monotonic() - t0 < 30
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert 'not reachable' in lines[0] and env['DASK_SCHEDULER_ADDRESS'] in lines[0]
    assert 'Traceback' not in r.stderr
    assert not (tmp_path / 'out').exists()


@pytest.mark.timeout(30)
def test_bag_sent_back_is_written_whole(tmp_path):
    """A bag that comes back as tar bytes lands under its name, files unchanged."""
    from rosmotor.graph import cluster
    bag = tmp_path / 'work' / 'run-a'
    bag.mkdir(parents=True)
    (bag / 'run-a.mcap').write_bytes(os.urandom(5000))
    (bag / 'metadata.yaml').write_text('x: 1\n')
    out = tmp_path / 'out'
    out.mkdir()
    path = cluster.write_returned({'name': 'run-a', 'tar': cluster._tar_bytes(str(bag))},
                                  str(out))
    assert path == str(out / 'run-a')
    assert _bag_files(path) == _bag_files(str(bag))
    assert os.listdir(out) == ['run-a']


@pytest.mark.timeout(30)
@pytest.mark.parametrize('text, words', [
    ('- observer: nope\n', 'observer must be one of'),
    ('- mode: parallel\n', 'mode must be one of'),
    ('- {name: a}\n- {name: a}\n', 'name a is used twice'),
    ('- colour: red\n', 'unknown key colour'),
    ('- param: [ii_observer.k1=-1]\n', 'run 1'),
    ('{}\n', 'non-empty YAML list'),
])
def test_bad_grid_file_is_one_line(tmp_path, text, words):
    """A bad grid file is refused before anything runs, naming the run and the problem."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text(text)
    r = rosmotor(['grid', str(grid), '--out', str(tmp_path / 'out')], _env(), timeout=25,
                 check=False)
    assert r.returncode == 2
    assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert 'Traceback' not in r.stderr
    assert not (tmp_path / 'out').exists()


@pytest.mark.graph
@pytest.mark.timeout(240)
def test_ctrl_c_stops_the_grid_and_keeps_finished_bags(tmp_path):
    """Ctrl-C on the client: the running run stops, the finished bag stays whole."""
    from rosmotor.wire.bag import bag_holds
    grid = tmp_path / 'grid.yaml'
    grid.write_text(GRID % {'d1': 1, 'd2': 60})
    out = tmp_path / 'out'
    p = subprocess.Popen([os.path.join(BIN_DIR, 'rosmotor'), 'grid', str(grid), '--out',
                          str(out), '--quiet', '--jobs', '2'], env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        first = out / '01-ii_observer-noise0-seed0'
        _wait(lambda: first.is_dir(), 120, 'first bag')
        launch = _wait(lambda: _launch_of({p.pid}, 300, 'sm-noisy'), 120, 'second run going')[0]
        os.kill(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    assert p.returncode == 130, err
    assert 'interrupted' in err
    assert not os.path.exists('/proc/%d' % launch) or \
        open('/proc/%d/stat' % launch).read().split()[2] == 'Z'
    assert bag_holds(str(first), ['ii_observer', 'sm_observer']) == (True, 1000)
    assert sorted(os.listdir(out)) == [first.name]


@pytest.mark.timeout(300)
def test_paper_report_batch_runs_on_cluster_equal_local(cluster, tmp_path):
    """The report's batch section (`rosmotor paper --scheduler`) gives the local numbers."""
    import functools

    from distributed import Client

    from rosmotor.analysis.report import beyond
    from rosmotor.analysis.sweep import simulate_batch
    local = tmp_path / 'local'
    remote = tmp_path / 'remote'
    for d in (local, remote):
        d.mkdir()
    beyond(str(local), seeds=2, duration=0.5, jobs=1)
    with Client(cluster.address, timeout=30) as client:
        beyond(str(remote), seeds=2, duration=0.5,
               simulate=functools.partial(simulate_batch, client=client))
    rows = [json.loads((d / 'beyond.json').read_text())['rows'] for d in (local, remote)]
    assert len(rows[0]) == 2 * 3 * 2
    assert rows[0] == rows[1]


@pytest.mark.timeout(60)
@pytest.mark.parametrize('command', ['grid', 'sweep'])
@pytest.mark.parametrize('address', ['tcp://127.0.0.1:notaport', 'tcp://127.0.0.1:99999'])
def test_bad_scheduler_address_is_one_line(tmp_path, command, address):
    """An address that names no scheduler: one line naming it, at once, nothing else."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text(GRID % {'d1': 1, 'd2': 1})
    args = (['grid', str(grid)] if command == 'grid' else
            ['sweep', '--param', 'ii_observer.k1', '--values', '1,2', '--duration', '0.5'])
    r = rosmotor(args + ['--out', str(tmp_path / 'out'), '--scheduler', address], _env(),
                 timeout=50, check=False)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert 'scheduler %s: not a scheduler address' % address in lines[0]
    assert not (tmp_path / 'out').exists()


# A worker preload that lets two batch chunks through, then holds every later one
# until the file ``open`` appears in the gate folder: the sweep cannot finish before the
# test has killed the scheduler, however fast the runs are.
GATE = """\
import os
import time

import rosmotor.sim.batch as batch

GATE = %r
# The worker imports a preload more than once (and from a copy): wrap only once.
_run_chunk = getattr(batch, '_ungated_run_chunk', batch.run_chunk)
batch._ungated_run_chunk = _run_chunk
_calls = [0]


def run_chunk(*args, **kw):
    _calls[0] += 1
    if _calls[0] > 2:
        open(os.path.join(GATE, 'held'), 'w').close()
        deadline = time.monotonic() + 240
        while not os.path.exists(os.path.join(GATE, 'open')) and time.monotonic() < deadline:
            time.sleep(0.05)
    return _run_chunk(*args, **kw)


batch.run_chunk = run_chunk
"""


@pytest.fixture
def own_cluster(tmp_path):
    """
    A scheduler and one worker of this test's own (the test kills the scheduler).

    The worker holds every batch chunk after its second until ``own_cluster.gate``
    holds a file ``open``.
    """
    c = Cluster(str(tmp_path / 'dask'))
    c.gate = tmp_path / 'gate'
    c.gate.mkdir()
    (c.gate / 'gate.py').write_text(GATE % str(c.gate))
    try:
        c.add_worker(preload=c.gate / 'gate.py')
        yield c
    finally:
        (c.gate / 'open').touch()
        c.close()


def _rosmotor_bg(args):
    return subprocess.Popen([os.path.join(BIN_DIR, 'rosmotor')] + args, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _finish(p, timeout):
    try:
        return p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


@pytest.mark.timeout(300)
def test_scheduler_killed_mid_sweep_keeps_the_finished_runs(own_cluster, tmp_path):
    """The scheduler dies with chunks done: one line naming it; the runs done are kept."""
    args = ['sweep', '--param', 'ii_observer.k1', '--values', '1:2:12', '--duration', '2',
            '--quiet']
    rosmotor(args + ['--out', str(tmp_path / 'local'), '--jobs', '2'], _env())
    p = _rosmotor_bg(args + ['--out', str(tmp_path / 'cl'), '--jobs', '12', '--scheduler',
                             own_cluster.address])
    try:
        _wait(lambda: (own_cluster.gate / 'held').exists() and own_cluster.tasks_done() >= 2,
              200, 'two chunks done and the third held')
        own_cluster.kill_scheduler()
    finally:
        (own_cluster.gate / 'open').touch()
        out, err = _finish(p, 120)
    assert p.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert 'scheduler %s: lost mid-sweep' % own_cluster.address in lines[0]
    assert 'a partial sweep' in lines[0] and 'Traceback' not in err
    with open(tmp_path / 'cl' / 'sweep.json') as f:
        part = json.load(f)
    local, _, _ = _sweep_rows(tmp_path / 'local')
    assert part['complete'] is False and part['window']['reproduces'] is None
    assert 2 <= len(part['runs']) < 12
    assert part['missing_runs'] == 12 - len(part['runs'])
    by_value = {r['value']: r for r in local}
    assert all(r == by_value[r['value']] for r in part['runs'])
    assert 'Partial sweep' in (tmp_path / 'cl' / 'sweep.md').read_text()


@pytest.mark.graph
@pytest.mark.timeout(400)
def test_scheduler_killed_mid_grid_keeps_the_finished_bags(own_cluster, tmp_path):
    """The scheduler dies while the second run runs: one line; the first bag stays whole."""
    from rosmotor.wire.bag import bag_holds
    grid = tmp_path / 'grid.yaml'
    grid.write_text(GRID % {'d1': 1, 'd2': 60})
    out = tmp_path / 'cl'
    p = _rosmotor_bg(['grid', str(grid), '--out', str(out), '--quiet', '--scheduler',
                      own_cluster.address])
    try:
        first = out / '01-ii_observer-noise0-seed0'
        _wait(lambda: first.is_dir(), 240, 'first bag')
        own_cluster.kill_scheduler()
    finally:
        _, err = _finish(p, 120)
    assert p.returncode == 2, err
    lines = [line for line in err.strip().splitlines() if not line.startswith('grid: ')]
    assert len(lines) == 1, err
    assert 'scheduler %s: lost mid-grid; 1 of 2 run(s) had finished; their bags are in %s' % (
        own_cluster.address, out) in lines[0]
    assert 'Traceback' not in err and 'KeyError' not in err
    assert bag_holds(str(first), ['ii_observer', 'sm_observer']) == (True, 1000)


@pytest.mark.graph
@pytest.mark.timeout(400)
def test_worker_that_reads_but_cannot_write_out_sends_the_bags_back(tmp_path):
    """
    --out mounted read-only on the worker (it reads the probe): the bags come back as bytes.
    """
    if os.geteuid() != 0 or not shutil.which('unshare'):
        pytest.skip('a read-only mount for one process needs root and unshare')
    out = tmp_path / 'cl'
    out.mkdir()
    # The worker runs in a mount namespace of its own where --out is read-only.
    ro = ['unshare', '--mount', '--propagation', 'private', 'sh', '-c',
          'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" && exec "$@"', str(out)]
    c = Cluster(str(tmp_path / 'dask'))
    try:
        c.add_worker(wrap=ro)
        grid = tmp_path / 'grid.yaml'
        grid.write_text(GRID % {'d1': 1, 'd2': 1})
        r = rosmotor(['grid', str(grid), '--out', str(out), '--scheduler', c.address,
                      '--no-report'], _env(), timeout=300, check=False)
    finally:
        c.close()
    assert r.returncode == 0, r.stderr
    assert r.stderr.count('(bag sent back)') == 2, r.stderr
    assert 'retried' not in r.stderr
    from rosmotor.wire.bag import bag_holds
    for name in ('01-ii_observer-noise0-seed0', 'sm-noisy'):
        assert bag_holds(str(out / name), ['ii_observer', 'sm_observer']) == (True, 1000)
    assert not [n for n in os.listdir(out) if n.startswith('.')]
