"""Faults and bad input: nothing hangs, nothing is lost, every error is named."""
import io
import os
import signal
import sys
import time

import pytest

from graphutil import alive, children, cmdline, rosmotor, run_on_then_stop, running, start, \
    wait_for_ticks
from rosmotor.wire import msgs
from rosmotor.wire.bag import read_raw, Run
from rosmotor.wire.baginfo import integrity

pytestmark = pytest.mark.graph
BOTH = ['ii_observer', 'sm_observer']
LOCKSTEP = [t.name for t in msgs.topics(BOTH) if t.lockstep]


def _node_pid(launcher, node):
    pids = [k for k in children(launcher.pid) if cmdline(k).split()[1].endswith('/' + node)]
    assert len(pids) == 1, (node, [cmdline(k) for k in children(launcher.pid)])
    return pids[0]


def _kill_during_run(tmp_path, env, victim, extra=(), duration='3'):
    bag = str(tmp_path / 'bag')
    args = ['launch', '--bag', bag, '--duration', duration, '--quiet'] + list(extra)
    with running(args, env) as p:
        wait_for_ticks(p, 800)
        kids = children(p.pid)
        os.kill(_node_pid(p, victim), signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = p.communicate(timeout=180)
        t_end = time.monotonic()
    assert not [k for k in kids if alive(k)], 'orphan node processes'
    assert 'Traceback' not in err
    return bag, p.returncode, out, err, t_end - t_kill


@pytest.mark.timeout(240)
def test_standby_observer_dies_run_completes(tmp_path, ros_env):
    bag, rc, out, err, _ = _kill_during_run(tmp_path, ros_env, 'sm_observer')
    assert rc == 0, err
    assert 'warning' in err.lower() and 'sm_observer ended' in err
    raw = read_raw(bag)
    n, problems, ended = integrity(raw, 1000000, LOCKSTEP)
    assert problems == []
    assert n == 3000
    assert 800 <= ended['sm_observer'] < 3000
    for topic in ('/plant/measurement', '/controller/torque', '/ii_observer/estimate'):
        assert len(raw[topic]) == 3000


@pytest.mark.timeout(240)
def test_active_observer_dies_controller_fails_over(tmp_path, ros_env):
    bag, rc, out, err, _ = _kill_during_run(tmp_path, ros_env, 'ii_observer')
    assert rc == 0, err
    run = Run(bag)
    swaps = run.strings('/controller/active_observer')
    assert [s for _, s in swaps] == ['ii_observer', 'sm_observer']
    k = swaps[1][0] // 1000000
    frames = run.series('/controller/torque')['frame_id']
    assert len(frames) == 3000
    assert set(frames[:k]) == {'ii_observer'} and set(frames[k:]) == {'sm_observer'}
    assert len(run.raw['/ii_observer/estimate']) <= k + 1


@pytest.mark.timeout(240)
def test_active_observer_dies_without_standby_ends_run(tmp_path, ros_env):
    bag, rc, out, err, _ = _kill_during_run(
        tmp_path, ros_env, 'ii_observer', ['--param', 'controller.observers=[ii_observer]'])
    assert rc != 0
    assert 'ii_observer' in err
    info = rosmotor(['bag', 'info', bag], ros_env)
    assert 'complete' in info.stdout


@pytest.mark.timeout(240)
@pytest.mark.parametrize('victim', ['plant', 'controller', 'sim_clock'])
def test_core_node_dies_run_ends_named(victim, tmp_path, ros_env):
    bag, rc, out, err, dt = _kill_during_run(tmp_path, ros_env, victim, duration='60')
    assert rc != 0
    assert 'node %s exited' % victim in err
    assert dt < 30.0, 'the run took %.0f s to end' % dt
    info = rosmotor(['bag', 'info', bag], ros_env)
    assert 'complete' in info.stdout and 'no gaps' in info.stdout


@pytest.mark.timeout(120)
def test_node_that_cannot_start_is_named(tmp_path, ros_env, domain, monkeypatch):
    from rosmotor import config
    from rosmotor.graph.launch import Graph, LaunchError
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    cfg = config.load(overrides=[('sim_clock.duration', 2.0)])
    g = Graph(cfg, str(tmp_path / 'a'), commands={'plant': ['/nonexistent/plant']})
    with pytest.raises(LaunchError, match='node plant failed to start'):
        g.run(show_progress=False)
    assert not [k for k in g.procs.values() if k.poll() is None]

    g = Graph(cfg, str(tmp_path / 'b'),
              commands={'plant': [sys.executable, '-c', 'import sys; sys.exit(5)']})
    t0 = time.monotonic()
    assert g.run(show_progress=False) == 1
    assert g.failed == ['plant'] and g.procs['plant'].returncode == 5
    assert time.monotonic() - t0 < 60
    assert not [k for k in g.procs.values() if k.poll() is None]


# An SM observer that never joins the graph, and one whose node joins but never answers.
_ABSENT = 'import time; time.sleep(300)'
_MUTE = ('import sys, rclpy; from rclpy.task import Future; rclpy.init(args=sys.argv); '
         'n = rclpy.create_node("sm_observer"); '
         'rclpy.spin_until_future_complete(n, Future(), timeout_sec=300)')


@pytest.mark.timeout(180)
@pytest.mark.parametrize('silent, line', [
    (_ABSENT, 'tick 0: waiting for nodes sm_observer (not on the graph yet)'),
    (_MUTE, 'tick 0: waiting for /sm_observer/estimate, /sm_observer/parameters'),
], ids=['never-on-the-graph', 'on-the-graph-never-answers'])
def test_a_stuck_run_names_what_the_clock_waits_for(silent, line, tmp_path, ros_env, domain,
                                                    monkeypatch):
    from rosmotor import config
    from rosmotor.graph.launch import Graph
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    # Both waits shorter than their defaults (10 s and 60 s). Tick 0 waits for every node of
    # the run to be on the graph, then for every node's answer; the clock says again what it
    # waits for whenever that changes, so its last line names the silent observer once every
    # other node has started, however long that takes within the launcher's 30 s.
    cfg = config.load(overrides=[('sim_clock.duration', 2.0), ('sim_clock.stall_log', 1.0)])
    out = io.StringIO()
    g = Graph(cfg, str(tmp_path / 'bag'), commands={'sm_observer': [sys.executable, '-c',
                                                                    silent]},
              stream=out, stall_timeout=30.0)
    assert g.run(show_progress=False) == 1
    said = out.getvalue()
    assert 'no progress for' in said, said
    assert 'launch: sim_clock: %s\n' % line in said, said
    assert not [k for k in g.procs.values() if k.poll() is None]


@pytest.mark.timeout(120)
def test_divergence_names_node_tick_and_variable(tmp_path, ros_env):
    bag = str(tmp_path / 'div')
    r = rosmotor(['launch', '--bag', bag, '--duration', '5', '--quiet',
                  '--param', 'plant.x2_0=1e300'], ros_env, check=False)
    assert r.returncode != 0
    import re
    m = re.search(r'node (\w+) exited with code 3\n.*\1 diverged at tick (\d+) '
                  r'\(t = [0-9.e+-]+ s\): (\w+) = ', r.stderr)
    assert m, r.stderr
    assert 'Traceback' not in r.stderr
    assert os.path.isfile(os.path.join(bag, 'metadata.yaml'))


@pytest.mark.timeout(60)
@pytest.mark.parametrize('bad, name', [
    (['--param', 'ii_observer.k1=-1'], 'ii_observer.k1'),
    (['--param', 'plant.theta1=nan'], 'plant.theta1'),
    (['--param', 'sm_observer.c1=0'], 'sm_observer.c1'),
    (['--param', 'sim_clock.dt=0'], '.dt'),
    (['--param', 'sim_clock.dt=-0.001'], '.dt'),
    (['--param', 'controller.active_observer=kalman'], 'controller.active_observer'),
    (['--config', '/nonexistent/paper.yaml'], '/nonexistent/paper.yaml'),
])
def test_bad_configuration_refused_before_start(bad, name, tmp_path, ros_env):
    bag = str(tmp_path / 'never')
    r = rosmotor(['launch', '--bag', bag, '--quiet'] + bad, ros_env, check=False)
    assert r.returncode != 0
    assert name in r.stderr and 'Traceback' not in r.stderr
    assert not os.path.exists(bag)


@pytest.mark.timeout(60)
def test_malformed_yaml_refused(tmp_path, ros_env):
    cfg = tmp_path / 'bad.yaml'
    cfg.write_text('plant:\n  ros__parameters: {theta1: [\n')
    r = rosmotor(['launch', '--config', str(cfg), '--bag', str(tmp_path / 'x')], ros_env,
                 check=False)
    assert r.returncode != 0 and 'malformed YAML' in r.stderr and str(cfg) in r.stderr
    assert 'Traceback' not in r.stderr


@pytest.mark.timeout(240)
def test_bad_runtime_parameters_refused_run_unaffected(tmp_path, ros_env):
    bag = str(tmp_path / 'bag')
    # Paced, and far longer than the test: every refusal meets a running graph, however long
    # each command takes. It runs on for 500 ticks after the last one, then stops by Ctrl-C.
    with running(['launch', '--bag', bag, '--duration', '3600', '--quiet',
                  '--param', 'sim_clock.real_time_factor=2.0'], ros_env) as p:
        wait_for_ticks(p, 100)
        for node, name, value, why in [
                ('/sim_clock', 'real_time_factor', '-1.0', 'real_time_factor'),
                ('/controller', 'active_observer', '3', 'type'),
                ('/ii_observer', 'k1', '2.0', 'read-only')]:
            r = rosmotor(['param', 'set', node, name, value], ros_env, timeout=60, check=False)
            assert r.returncode != 0, (node, name, r.stdout)
            assert why in r.stderr.lower() or why in r.stderr, r.stderr
            assert 'Traceback' not in r.stderr
        out, err = run_on_then_stop(p, 500)
    assert p.returncode == 130, err
    n, problems, ended = integrity(read_raw(bag), 1000000, LOCKSTEP)
    assert (problems, ended) == ([], {}) and n >= 600
    assert 'holds %d complete ticks' % n in err, err


def _foreign_bag(path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=ts)
        w.write(c, 1, msgs.encode_string('hello'))


@pytest.fixture(scope='module')
def bad_bags(tmp_path_factory):
    d = tmp_path_factory.mktemp('bad')
    empty = d / 'empty'
    empty.mkdir()
    (d / 'afile').write_text('not a bag')
    garbage = d / 'garbage'
    garbage.mkdir()
    (garbage / 'metadata.yaml').write_text('::: not yaml [')
    _foreign_bag(str(d / 'foreign'))
    good = str(d / 'good')
    rosmotor(['reference', '--bag', good, '--duration', '1', '--quiet'], dict(os.environ))
    trunc = d / 'truncated'
    trunc.mkdir()
    for f in os.listdir(good):
        data = open(os.path.join(good, f), 'rb').read()
        if f.endswith('.mcap'):
            f = 'truncated.mcap'
            data = data[:len(data) // 2]
        (trunc / f).write_bytes(data)
    meta = (trunc / 'metadata.yaml').read_text().replace('good.mcap', 'truncated.mcap')
    (trunc / 'metadata.yaml').write_text(meta)
    return {'missing': str(d / 'nope'), 'empty': str(empty), 'file': str(d / 'afile'),
            'garbage': str(garbage), 'foreign': str(d / 'foreign'), 'truncated': str(trunc)}


@pytest.mark.timeout(120)
@pytest.mark.parametrize('kind', ['missing', 'empty', 'file', 'garbage', 'foreign', 'truncated'])
@pytest.mark.parametrize('command', ['bag info', 'replay', 'compare'])
def test_unusable_bags_named_clearly(command, kind, bad_bags, tmp_path, ros_env):
    path = bad_bags[kind]
    args = command.split() + [path]
    if command == 'compare':
        args += ['--out', str(tmp_path / 'cmp')]
    if command == 'replay':
        args += ['--observer', 'ii_observer', '--bag', str(tmp_path / 're')]
    r = rosmotor(args, ros_env, timeout=90, check=False)
    assert r.returncode != 0, r.stdout
    assert path in r.stderr, r.stderr
    assert 'Traceback' not in r.stderr


@pytest.mark.timeout(120)
def test_every_node_is_localhost_only(tmp_path, ros_env):
    env = dict(ros_env)
    env.pop('ROS_AUTOMATIC_DISCOVERY_RANGE')
    args = ['launch', '--bag', str(tmp_path / 'b'), '--duration', '30', '--quiet']
    with running(args, env) as p:
        wait_for_ticks(p, 10)
        kids = children(p.pid)
        assert len(kids) == 6
        for k in kids:
            with open('/proc/%d/environ' % k, 'rb') as f:
                environ = dict(e.split(b'=', 1) for e in f.read().split(b'\0') if b'=' in e)
            assert environ[b'ROS_AUTOMATIC_DISCOVERY_RANGE'] == b'LOCALHOST', cmdline(k)
            assert environ[b'ROS_DOMAIN_ID'] == ros_env['ROS_DOMAIN_ID'].encode()
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=60)


@pytest.mark.timeout(120)
def test_ctrl_c_during_startup_and_forced_stop(tmp_path, ros_env):
    # Ctrl-C while the nodes are still starting: clean stop, no orphans.
    p = start(['launch', '--bag', str(tmp_path / 'a'), '--duration', '30', '--quiet'], ros_env)
    t_end = time.monotonic() + 30
    while len(children(p.pid)) < 6 and time.monotonic() < t_end:
        time.sleep(0.01)
    kids = children(p.pid)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=90)
    assert p.returncode == 130 and 'Traceback' not in err
    assert not [k for k in kids if alive(k)]
    # A second Ctrl-C forces: every node is killed at once.
    args = ['launch', '--bag', str(tmp_path / 'b'), '--duration', '30', '--quiet']
    with running(args, ros_env) as p:
        wait_for_ticks(p, 10)
        kids = children(p.pid)
        p.send_signal(signal.SIGINT)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=90)
    assert p.returncode != 0 and 'Traceback' not in err
    assert not [k for k in kids if alive(k)]
    # What the last line claims is what bag info reads from the bag.
    info = rosmotor(['bag', 'info', str(tmp_path / 'b')], ros_env, check=False)
    if 'NOT CLOSED' in info.stdout:
        readable = int(info.stdout.split('readable: ')[1].split()[0])
        assert 'was not closed; %d complete ticks are readable' % readable in err, err
    else:
        n = int(info.stdout.split('ticks of dt')[0].split()[-1])
        assert 'holds %d complete ticks' % n in err, err
