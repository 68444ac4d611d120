"""
rosmotor as a user of a real ROS 2 install sees it: colcon-built, run through ``ros2``.

The ``ros2`` command line is the real one (ros2cli jazzy: on PATH, or the wheels
of ``../shared/ros2cli`` that ``scripts/_env.sh`` installs into the environment).
``rosmotor launch`` then starts every node through ``ros2 run``, which ignores
SIGINT and waits for its node: these tests stop such graphs every way a user
can and count the processes left (there must be none).
"""
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from graphutil import assert_same_bag, wait_for_ticks
from rosmotor.wire.bag import Run

pytestmark = pytest.mark.graph
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
NODES = ('sim_clock', 'plant', 'ii_observer', 'sm_observer', 'controller', 'recorder')
IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'bags', 'out',
                                '__pycache__', '*.egg-info', '.pytest_cache', 'paper')


def _ros2():
    found = shutil.which('ros2') or shutil.which('ros2', path=BIN)
    if not found:
        pytest.skip('no `ros2` command: neither on PATH nor installed from ../shared/ros2cli '
                    '(scripts/_env.sh installs it when ../shared/ros2cli/wheels exists)')
    return found


@pytest.fixture(scope='module')
def ws(tmp_path_factory):
    """
    A colcon workspace that built rosmotor, and the environment of a user who sourced it.
    """
    ros2 = _ros2()
    root = tmp_path_factory.mktemp('ros2ws')
    shutil.copytree(ROOT, str(root / 'src' / 'rosmotor'), ignore=IGNORE)
    env = dict(os.environ, PATH=os.pathsep.join(
        [os.path.dirname(ros2), BIN, os.environ.get('PATH', '')]))
    env.pop('PYTHONPATH', None)
    r = subprocess.run([os.path.join(BIN, 'colcon'), 'build', '--base-paths', 'src'],
                       cwd=str(root), env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    prefix = root / 'install' / 'rosmotor'
    site = [str(p) for p in (prefix / 'lib').glob('python3*/site-packages')]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(prefix), sys.prefix])
    env['PYTHONPATH'] = site[0]
    env['PATH'] = os.pathsep.join([str(prefix / 'bin'), env['PATH']])
    exe = str(prefix / 'lib' / 'rosmotor' / 'rosmotor')
    # The installed copy's compiled steps are cache entries of their own (its source has
    # another path): compiled here once, not in the nodes of a test that times its run.
    from rosmotor.graph.domains import lease
    held = lease(exclude=(int(os.environ.get('ROS_DOMAIN_ID', '0') or 0),))
    try:
        r = subprocess.run([exe, 'launch', '--composed', '--duration', '0.02', '--quiet',
                            '--bag', str(root / 'warm')], env=_env({'env': env}, held.domain_id),
                           capture_output=True, text=True, timeout=600)
    finally:
        held.release()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return {'root': str(root), 'env': env, 'prefix': str(prefix), 'rosmotor': exe}


def _env(ws, domain):
    return dict(ws['env'], ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')


def _procs_of(ws):
    """
    PIDs of live processes that run something of the workspace (``ros2 run`` or a node).
    """
    marker = ws['root'].encode()
    out = []
    for name in os.listdir('/proc'):
        if not name.isdigit() or int(name) == os.getpid():
            continue
        try:
            with open('/proc/%s/cmdline' % name, 'rb') as f:
                cmd = f.read()
            with open('/proc/%s/stat' % name) as f:
                state = f.read().rsplit(')', 1)[-1].split()[0]
        except OSError:
            continue
        if marker in cmd and state != 'Z' and b' launch ' not in cmd.replace(b'\0', b' '):
            out.append(int(name))
    return out


def _ros2_run_nodes(ws):
    """
    ``{node: pid}`` of the graph's node processes started by ``ros2 run``.
    """
    out = {}
    for pid in _procs_of(ws):
        try:
            with open('/proc/%d/cmdline' % pid, 'rb') as f:
                argv = f.read().split(b'\0')
            with open('/proc/%d/stat' % pid) as f:
                ppid = int(f.read().rsplit(')', 1)[-1].split()[1])
            with open('/proc/%d/cmdline' % ppid, 'rb') as f:
                parent = f.read().split(b'\0')
        except OSError:
            continue
        if len(argv) > 1 and b'ros2' in b' '.join(parent[:2]) and b'run' in parent:
            out[os.path.basename(argv[1].decode())] = pid
    return out


def _launch(ws, domain, args):
    return subprocess.Popen([ws['rosmotor'], 'launch', '--quiet'] + list(args),
                            env=_env(ws, domain), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _none_left(ws, timeout=30.0):
    """
    Wait until no process of the workspace runs; returns those left at the deadline.
    """
    deadline = time.monotonic() + timeout
    left = _procs_of(ws)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = _procs_of(ws)
    return left


def _nothing_left(ws):
    """
    Processes of the workspace still alive (killed here, so that none outlives the test).
    """
    left = _procs_of(ws)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return left


def _limit(seconds, startup_s):
    """
    A time limit of ``seconds`` on a quiet machine, as long as this run's own start-up took.

    Starting the six nodes through ``ros2 run`` costs more than stopping them; on a loaded
    machine both take longer, so a stop is measured against the start-up of the same run
    (about 4 s on a quiet 2-core machine) and the verdict does not depend on the load.
    """
    return max(seconds, 1.5 * startup_s)


@contextlib.contextmanager
def _launched(ws, domain, args):
    """
    A background ``rosmotor launch`` of the workspace, killed by PID if the block leaves it.

    ``p.started`` is the ``time.monotonic()`` of its start.
    """
    p = _launch(ws, domain, args)
    p.started = time.monotonic()
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.timeout(900)
def test_ros2_knows_every_executable(ws):
    env = ws['env']
    r = subprocess.run(['ros2', 'pkg', 'executables', 'rosmotor'], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    listed = {line.split()[1] for line in r.stdout.splitlines()}
    assert set(NODES) | {'rosmotor', 'ekf_observer', 'observer'} <= listed, r.stdout
    for node in NODES:
        h = subprocess.run(['ros2', 'run', 'rosmotor', node, '--help'], env=env,
                           capture_output=True, text=True, timeout=60)
        assert h.returncode == 0 and 'usage: %s' % node in h.stdout, (node, h.stdout, h.stderr)


@pytest.mark.timeout(300)
def test_normal_end_through_ros2_run_leaves_nothing(ws, domain, tmp_path):
    bag, ref = str(tmp_path / 'g'), str(tmp_path / 'ref')
    run = ['--duration', '3', '--noise', '3e-4']
    seen = {}
    with _launched(ws, domain, run + ['--bag', bag]) as p:
        wait_for_ticks(p, 200)
        startup_s = time.monotonic() - p.started
        seen = _ros2_run_nodes(ws)
        # From near the last tick (the run marker is refreshed every 0.25 s) to the exit:
        # the last few hundred ticks, then the whole stop.
        wait_for_ticks(p, 2500)
        t_last = time.monotonic()
        out, err = p.communicate(timeout=240)
        stop_s = time.monotonic() - t_last
    assert set(seen) == set(NODES), 'not started through ros2 run: %s' % seen
    assert p.returncode == 0, err
    assert 'did not stop' not in err and 'leftover' not in err, err
    assert _nothing_left(ws) == [], 'processes left after the launcher ended'
    assert all(not os.path.exists('/proc/%d' % pid) for pid in seen.values())
    limit = _limit(6.0, startup_s)
    assert stop_s < limit, 'the graph took %.1f s to end after tick 2500 of 3000 (limit ' \
        '%.1f s: it took %.1f s to start)' % (stop_s, limit, startup_s)
    subprocess.run([ws['rosmotor'], 'reference', '--quiet', '--bag', ref] + run,
                   env=ws['env'], check=True, timeout=120)
    assert_same_bag(ref, bag)


@pytest.mark.timeout(300)
@pytest.mark.parametrize('how', ['ctrl-c', 'sigterm'])
def test_stop_through_ros2_run_is_ordered_and_complete(how, ws, domain, tmp_path):
    bag = str(tmp_path / 'g')
    with _launched(ws, domain, ['--duration', '60', '--bag', bag]) as p:
        wait_for_ticks(p, 200)
        startup_s = time.monotonic() - p.started
        wait_for_ticks(p, 1500)
        t0 = time.monotonic()
        if how == 'ctrl-c':
            os.killpg(p.pid, signal.SIGINT)   # what a terminal does: the whole group
        else:
            p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=120)
        took = time.monotonic() - t0
    assert _nothing_left(ws) == [], 'processes left after the stop'
    assert p.returncode == (130 if how == 'ctrl-c' else 143), err
    assert 'did not stop' not in err, err
    limit = _limit(15.0, startup_s)
    assert took < limit, 'the stop took %.1f s (limit %.1f s: it took %.1f s to start)' % (
        took, limit, startup_s)
    run = Run(bag)   # closed: metadata.yaml, indexed
    n = len(run.raw['/clock'])
    assert 1500 <= n < 60000
    assert 'holds %d complete ticks' % n in err, err
    for topic in ('/plant/measurement', '/plant/state', '/controller/torque'):
        assert len(run.raw[topic]) == n


@pytest.mark.timeout(300)
def test_node_that_dies_under_ros2_run_ends_the_run_cleanly(ws, domain, tmp_path):
    bag = str(tmp_path / 'g')
    with _launched(ws, domain, ['--duration', '60', '--bag', bag]) as p:
        wait_for_ticks(p, 1000)
        os.kill(_ros2_run_nodes(ws)['plant'], signal.SIGKILL)
        out, err = p.communicate(timeout=120)
    assert _nothing_left(ws) == []
    assert p.returncode == 1 and 'node plant exited' in err, err
    assert 'did not stop' not in err, err
    n = len(Run(bag).raw['/clock'])
    assert 'holds %d complete ticks' % n in err, err


@pytest.mark.timeout(300)
def test_second_ctrl_c_kills_everything(ws, domain, tmp_path):
    bag = str(tmp_path / 'g')
    with _launched(ws, domain, ['--duration', '60', '--bag', bag]) as p:
        wait_for_ticks(p, 1000)
        os.killpg(p.pid, signal.SIGINT)
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=60)
    assert _nothing_left(ws) == []
    assert p.returncode == 130, err
    assert 'Traceback' not in err
    # Whatever the bag holds is said as `bag info` reads it.
    assert 'complete ticks' in err, err


@pytest.mark.timeout(300)
def test_killed_launcher_leaves_no_node_and_a_closed_bag(ws, domain, tmp_path):
    """
    SIGKILL of the launcher: every node gets SIGTERM from the kernel and stops; the
    recorder closes the bag with the ticks it holds (README, "Stopping").
    """
    bag = str(tmp_path / 'g')
    with _launched(ws, domain, ['--duration', '60', '--bag', bag]) as p:
        wait_for_ticks(p, 1000)
        nodes = _ros2_run_nodes(ws)
        assert set(nodes) == set(NODES), nodes
        p.kill()
        p.wait(timeout=30)
        _none_left(ws, timeout=30.0)
    assert _nothing_left(ws) == [], 'processes outlived the killed launcher'
    run = Run(bag)
    n = len(run.raw['/clock'])
    assert n >= 1000
    assert len(run.raw['/plant/measurement']) >= n - 1


@pytest.mark.timeout(300)
def test_real_ros2_cli_on_a_live_graph(ws, domain, tmp_path):
    bag = str(tmp_path / 'live')
    env = _env(ws, domain)

    def ros2(*args, timeout=60):
        return subprocess.run(['ros2'] + list(args), env=env, capture_output=True, text=True,
                              timeout=timeout)

    def param(verb, *args):
        # Without the daemon (it would outlive the test); discovery gets a few seconds, and
        # on a loaded machine the node's parameter services may take longer to show: ask
        # again while the command says it did not reach the node.
        deadline = time.monotonic() + 60.0
        while True:
            r = ros2('param', verb, '--no-daemon', '--spin-time', '3', *args)
            said = r.stdout + r.stderr
            unreached = ('timed out waiting for parameter services' in said
                         or 'Node not found' in said)
            if not unreached or time.monotonic() > deadline:
                return r
    # Paced at real time and far longer than the test, however slow discovery is; the test
    # ends it by Ctrl-C.
    args = ['--duration', '3600', '--bag', bag, '--param', 'sim_clock.real_time_factor=1.0']
    with _launched(ws, domain, args) as p:
        wait_for_ticks(p, 200)
        # Discovery without the daemon takes its time on a loaded machine: ask until all show.
        deadline, names = time.monotonic() + 60.0, []
        while sorted(names) != sorted('/' + n for n in NODES) and time.monotonic() < deadline:
            names = ros2('node', 'list', '--no-daemon', '--spin-time', '3').stdout.split()
        assert sorted(names) == sorted('/' + n for n in NODES), names
        # The launcher's participant, which announces node exits, is there before any
        # exit, and hidden from the plain list above.
        launcher, names = '/_rosmotor_launch_%d' % p.pid, []
        while launcher not in names and time.monotonic() < deadline + 30.0:
            names = ros2('node', 'list', '-a', '--no-daemon', '--spin-time', '3').stdout.split()
        assert launcher in names, names
        # Typed and with the latched QoS: without the daemon, discovery may not have found
        # the publisher yet, and the message is transient-local.
        echo = ros2('topic', 'echo', '--once', '--no-daemon', '--spin-time', '5',
                    '--qos-durability', 'transient_local', '--qos-reliability', 'reliable',
                    '/controller/active_observer', 'std_msgs/msg/String')
        assert 'ii_observer' in echo.stdout, echo.stdout + echo.stderr
        desc = param('describe', '/ii_observer', 'k1')
        assert 'Min value' in desc.stdout and 'Max value' in desc.stdout, desc.stdout
        assert 'a finite number > 0' in desc.stdout, desc.stdout
        listed = subprocess.run([ws['rosmotor'], 'param', 'list', '/ii_observer', '--live',
                                 '--timeout', '30'], env=env, capture_output=True, text=True,
                                timeout=90)
        k1 = [line.split() for line in listed.stdout.splitlines() if line.startswith(
            'ii_observer.k1 ')]
        assert k1 and k1[0][:3] == ['ii_observer.k1', 'float', '1.0'], listed.stdout + \
            listed.stderr
        assert 'read-only' in k1[0]
        assert 'Read only: true' in desc.stdout.replace('True', 'true'), desc.stdout
        bad = param('set', '/controller', 'active_observer', 'kalman')
        assert 'must be one of' in bad.stdout + bad.stderr, bad.stdout + bad.stderr
        ro = param('set', '/controller', 'alpha1', '2.0')
        assert 'read-only' in (ro.stdout + ro.stderr).lower(), ro.stdout + ro.stderr
        ok = param('set', '/controller', 'active_observer', 'sm_observer')
        assert 'Set parameter successful' in ok.stdout, ok.stdout + ok.stderr
        got = param('get', '/controller', 'active_observer')
        assert 'sm_observer' in got.stdout, got.stdout
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
    assert _nothing_left(ws) == []
    assert p.returncode == 130, err
    run = Run(bag)
    swaps = run.strings('/controller/active_observer')
    assert [s for _, s in swaps] == ['ii_observer', 'sm_observer']
    k = swaps[1][0] // 1000000
    frames = run.series('/controller/torque')['frame_id']
    assert set(frames[:k]) == {'ii_observer'} and set(frames[k:]) == {'sm_observer'}
