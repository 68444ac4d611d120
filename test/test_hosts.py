"""The graph on two hosts (network namespaces joined by a veth pair): same bag, faults end it.

Host robot runs the plant, the clock and the recorder; host desk the observers and the
controller, as a robot's computer and a desk machine would. Each side is one
``rosmotor launch --nodes ... --peers OTHER``.
"""
import os
import signal

import netns
import pytest

from graphutil import alive, assert_same_bag, BIN, children, rosmotor, wait_for_ticks
from rosmotor.wire.bag import bag_holds, read_raw

pytestmark = pytest.mark.graph
ROBOT = 'sim_clock,plant,recorder'
DESK = 'ii_observer,sm_observer,controller'
RUN = ['--observer', 'ii_observer', '--noise', '3e-4', '--quiet']
#: What the tests give the launchers (their default is 10 s): the faults end within it.
PEER_TIMEOUT = ['--peer-timeout', '3']


@pytest.fixture
def hosts():
    yield from netns.two_hosts()


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """The reference loop's bag of 0.5 s."""
    bag = str(tmp_path_factory.mktemp('ref') / 'ref')
    rosmotor(['reference', '--bag', bag, '--duration', '0.5'] + RUN, dict(os.environ))
    return bag


def start(host, nodes, env, extra, bag=None):
    args = ['launch', '--nodes', nodes, '--peers', host.peer.address] + RUN + extra
    return host.popen([BIN] + args + (['--bag', bag] if bag else []), env)


def last_line(p):
    """Wait for a side to end; its exit code and the one line it ended with."""
    out, err = p.communicate(timeout=60)
    # The last line goes to stdout after a complete run, else to stderr.
    lines = [s for s in (out if p.returncode == 0 else err).splitlines() if s.strip()]
    return p.returncode, (lines[-1] if lines else ''), out + err


def kill_left(*launchers):
    """Kill what is left of the launchers (after a failed assertion)."""
    for p in launchers:
        if p is not None and p.poll() is None:
            p.kill()


def assert_whole_run(ends, ref, bag):
    """Both sides ended well after 500 ticks, and the bag is the reference loop's."""
    (ca, la, out_a), (cb, lb, out_b) = ends
    assert (ca, cb) == (0, 0), out_a + out_b
    assert lb == 'launch: the run ended on robot; last complete tick 499', out_b
    assert la.endswith('holds 500 complete ticks'), out_a
    assert_same_bag(ref, bag)


def nodes_of(*launchers):
    """PIDs of the node processes the launchers started."""
    return [c for p in launchers for c in children(p.pid)]


@pytest.mark.timeout(150)
def test_two_hosts_equal_the_reference_composed(hosts, reference, ros_env, tmp_path):
    """Each side composed; the clock waits for the other side's nodes and says so."""
    robot, desk = hosts
    bag = str(tmp_path / 'bag')
    a = start(robot, ROBOT, ros_env, ['--duration', '0.5', '--composed'], bag)
    try:
        line = a.stderr.readline()
        assert line == 'launch: waiting for nodes %s (not on the graph yet)\n' % ', '.join(
            DESK.split(',')), line
        b = start(desk, DESK, ros_env, ['--duration', '0.5', '--composed'])
        (ca, la, out_a), (cb, lb, out_b) = last_line(a), last_line(b)
    finally:
        for p in (a, locals().get('b')):
            if p is not None and p.poll() is None:
                p.kill()
    assert ca == 0, out_a
    assert cb == 0, out_b
    assert la == ('launch: sim_clock,plant,recorder on robot: the run ended; last complete '
                  'tick 499; bag %s holds 500 complete ticks' % bag), out_a
    assert lb == 'launch: the run ended on robot; last complete tick 499', out_b
    assert_same_bag(reference, bag)
    info = rosmotor(['bag', 'info', bag], ros_env).stdout
    assert ('hosts:    desk (ii_observer, sm_observer, controller); robot (sim_clock, '
            'plant, recorder)') in info, info


@pytest.mark.timeout(150)
def test_link_back_before_the_timeout_run_goes_on(hosts, reference, ros_env, tmp_path):
    """Multi-process sides; the link goes down for a moment mid-run: the same bag."""
    robot, desk = hosts
    bag = str(tmp_path / 'bag')
    extra = ['--duration', '0.5', '--peer-timeout', '20']
    a = start(robot, ROBOT, ros_env, extra, bag)
    b = start(desk, DESK, ros_env, extra)
    try:
        wait_for_ticks(a, 100)
        robot.link(False)
        try:
            # The outage itself, shorter than the launchers' timeout: a fault, not a wait.
            with pytest.raises(AssertionError, match='did not reach'):
                wait_for_ticks(a, 500, timeout=1.5)
        finally:
            robot.link(True)
        ends = last_line(a), last_line(b)
    finally:
        kill_left(a, b)
    assert_whole_run(ends, reference, bag)


@pytest.mark.timeout(150)
def test_a_swap_run_on_two_hosts_equals_the_reference(hosts, ros_env, tmp_path):
    """A swap mid-run, the robot side composed and the desk side one process per node."""
    robot, desk = hosts
    swap = ['--duration', '0.5', '--param', 'controller.swap_schedule=0.25:sm_observer']
    ref, bag = str(tmp_path / 'ref'), str(tmp_path / 'bag')
    rosmotor(['reference', '--bag', ref] + RUN + swap, dict(os.environ))
    a = start(robot, ROBOT, ros_env, swap + ['--composed'], bag)
    b = start(desk, DESK, ros_env, swap)
    try:
        ends = last_line(a), last_line(b)
    finally:
        kill_left(a, b)
    assert_whole_run(ends, ref, bag)


@pytest.mark.timeout(150)
def test_a_foreign_node_across_the_link_stops_the_run(hosts, ros_env, tmp_path):
    """A plant started by hand on desk, in the run's domain: robot's clock finds it."""
    from rosmotor import config
    from rosmotor.graph.domains import peer_env
    robot, desk = hosts
    bag = str(tmp_path / 'bag')
    a = start(robot, ROBOT, ros_env, ['--duration', '3600', '--composed'], bag)
    b = start(desk, DESK, ros_env, ['--duration', '3600', '--composed'])
    intruder = None
    try:
        wait_for_ticks(a, 100)
        params = tmp_path / 'foreign.yaml'
        params.write_text(config.to_params_yaml(config.load(None, [('plant.noise', 1e-3)])))
        intruder = desk.popen([os.path.join(os.path.dirname(BIN), 'plant'), '--ros-args',
                               '--params-file', str(params)],
                              dict(ros_env, **peer_env([robot.address])))
        (ca, la, out_a), (_, lb, out_b) = last_line(a), last_line(b)
    finally:
        for p in (a, b, intruder):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
    assert ca != 0, out_a + out_b
    assert 'another graph runs in ROS_DOMAIN_ID=%s' % ros_env['ROS_DOMAIN_ID'] in out_a, out_a
    closed, n = bag_holds(bag, ['ii_observer', 'sm_observer'])
    assert closed and n >= 100
    assert la.endswith('holds %d complete ticks' % n), out_a
    assert '; last complete tick ' in lb, out_b
    # What the bag holds is this graph's: the first n ticks of the reference loop.
    ref = str(tmp_path / 'ref')
    rosmotor(['reference', '--bag', ref, '--duration', '%.3f' % ((n + 2) / 1000.0)] + RUN,
             dict(os.environ))
    topics = ('/clock', '/plant/measurement', '/controller/torque')
    ra, rb = read_raw(ref, topics), read_raw(bag, topics)
    for topic in topics:
        assert rb[topic] == ra[topic][:len(rb[topic])], topic


def _fault(kind, robot, desk, a, b):
    if kind == 'link down':
        robot.link(False)
    elif kind == 'throttled':
        # Packets above the bucket's 100 bytes never pass: DDS samples, heartbeats and all.
        for h in (robot, desk):
            h.throttle(['rate', '1kbit', 'burst', '100', 'limit', '100'])
    elif kind == 'desk killed':
        for pid in children(b.pid):
            os.kill(pid, signal.SIGKILL)
    elif kind == 'Ctrl-C on desk':
        b.send_signal(signal.SIGINT)


@pytest.mark.timeout(150)
@pytest.mark.parametrize('kind', ['link down', 'throttled', 'desk killed', 'Ctrl-C on desk'])
def test_a_fault_ends_both_sides_in_one_line(kind, hosts, ros_env, tmp_path):
    """Each side ends within 30 s in one line naming the lost nodes and the last complete
    tick; the bag holds every complete tick, closed; no node is left."""
    import time
    robot, desk = hosts
    bag = str(tmp_path / 'bag')
    extra = ['--duration', '3600', '--composed'] + PEER_TIMEOUT
    a = start(robot, ROBOT, ros_env, extra, bag)
    b = start(desk, DESK, ros_env, extra)
    try:
        wait_for_ticks(a, 100)
        started = nodes_of(a, b)
        t0 = time.monotonic()
        _fault(kind, robot, desk, a, b)
        (ca, la, out_a), (cb, lb, out_b) = last_line(a), last_line(b)
        took = time.monotonic() - t0
    finally:
        for p in (a, b):
            if p.poll() is None:
                p.kill()
    assert took < 30, (took, out_a, out_b)
    assert not [pid for pid in started if alive(pid)]
    closed, n = bag_holds(bag, ['ii_observer', 'sm_observer'])
    assert closed and n >= 100
    assert la.endswith('; last complete tick %d; bag %s holds %d complete ticks'
                       % (n - 1, bag, n)), out_a
    assert '; last complete tick ' in lb, out_b
    if kind in ('link down', 'throttled'):
        assert ca == cb == 1, out_a + out_b
        assert la.startswith('launch: lost ii_observer, sm_observer, controller (on desk): '), la
        assert lb.startswith('launch: lost sim_clock, plant, recorder (on robot): '), lb
    elif kind == 'desk killed':
        assert ca == cb == 1, out_a + out_b
        lost = 'node composed (ii_observer, sm_observer, controller) exited with code -9'
        assert la.startswith('launch: the run failed on desk (%s); ' % lost), la
        assert lb.startswith('launch: ii_observer,sm_observer,controller on desk: run failed '
                             '(%s); ' % lost), lb
    else:
        assert ca == cb == 130, out_a + out_b
        assert la.startswith('launch: stopped by Ctrl-C on desk; '), la
        assert lb.startswith('launch: ii_observer,sm_observer,controller on desk: stopped by '
                             'Ctrl-C; '), lb


@pytest.mark.timeout(60)
@pytest.mark.parametrize('args, said', [
    (['--nodes', 'plant,kalman'], "--nodes plant,kalman: no node 'kalman' in this run"),
    (['--nodes', 'plant', '--peers', 'a b'], "--peers a b: 'a b' is not a host name"),
    (['--nodes', 'controller', '--bag', 'x'], '--bag x: the recorder does not run here'),
])
def test_bad_split_refused_in_one_line(args, said, ros_env, tmp_path):
    r = rosmotor(['launch', '--quiet'] + args, ros_env, timeout=50, check=False)
    assert r.returncode == 2
    assert r.stderr.startswith('rosmotor: ' + said) and r.stderr.count('\n') == 1, r.stderr
