"""
Graphs never hear each other, and the launcher never claims more than the bag holds.

Two launches in one user-set ROS_DOMAIN_ID (as with an ``export`` in ``.bashrc``):
the second is refused before any node starts. A foreign graph that joins the
domain during a run (nodes started by hand) is found by the clock within a
moment: the run stops, names the domain and keeps the bag closed.
"""
import os
import signal
import subprocess
import sys
import time

import pytest

from graphutil import assert_same_bag, rosmotor, running, start, wait_for_ticks
from rosmotor.graph.domains import EXIT_FOREIGN_GRAPH
from rosmotor.wire.bag import bag_holds, read_raw, Run

pytestmark = pytest.mark.graph
RUN = ['--noise', '3e-4', '--duration', '3', '--quiet']
BIN = os.path.dirname(sys.executable)


@pytest.mark.timeout(300)
@pytest.mark.parametrize('mode', [[], ['--composed']], ids=['multi-process', 'composed'])
def test_second_launch_in_a_user_set_domain_is_refused(mode, tmp_path, ros_env):
    ref, a, b = (str(tmp_path / n) for n in ('ref', 'a', 'b'))
    rosmotor(['reference', '--bag', ref] + RUN, ros_env)
    with running(['launch', '--bag', a] + RUN + mode, ros_env) as pa:
        wait_for_ticks(pa, 100)
        second = rosmotor(['launch', '--bag', b, '--noise', '0'] + RUN[2:] + mode, ros_env,
                          check=False, timeout=60)
        out, err = pa.communicate(timeout=240)
    assert second.returncode == 2
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1, second.stderr
    assert 'ROS_DOMAIN_ID=%s is in use by another rosmotor graph' % ros_env['ROS_DOMAIN_ID'] \
        in lines[0] and 'unset ROS_DOMAIN_ID' in lines[0]
    assert not os.path.exists(b)
    assert pa.returncode == 0, err
    assert_same_bag(ref, a)


def _foreign(env, tmp_path, what):
    """
    Start a foreign graph by hand in the same domain (no launcher, no domain lock).

    Its noise differs from the launched graph's, so any of its messages in the
    launched graph's bag would show.
    """
    from rosmotor import config
    params = tmp_path / 'foreign.yaml'
    cfg = config.load(None, [('sim_clock.duration', 60.0), ('plant.noise', 1e-3)])
    cfg['recorder'].update(bag=str(tmp_path / 'foreign_bag'))
    params.write_text(config.to_params_yaml(cfg))
    if what == 'composed':
        cmd = [sys.executable, '-m', 'rosmotor.nodes.composed']
    else:
        cmd = [os.path.join(BIN, what)]
    log = open(tmp_path / 'foreign.log', 'w')
    with log:
        return subprocess.Popen(cmd + ['--ros-args', '--params-file', str(params)], env=env,
                                stdout=subprocess.DEVNULL, stderr=log,
                                start_new_session=True)


def _assert_prefix_of(ref, bag, n, partial=False):
    """
    The first ``n`` ticks of every lockstep topic of ``bag`` are those of ``ref``.

    ``partial``: a stop may have come between the messages of tick n, some of which
    the bag then holds too.
    """
    topics = ('/clock', '/plant/state', '/plant/measurement', '/controller/torque')
    ra, rb = read_raw(ref, topics), read_raw(bag, topics)
    for topic in topics:
        assert len(rb[topic]) in ((n, n + 1) if partial else (n,)), topic
        assert rb[topic] == ra[topic][:len(rb[topic])], \
            '%s holds a message of another graph' % topic


def _first_to_end(procs, timeout):
    """The first of ``procs`` (Popens) to end."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for q in procs:
            if q.poll() is not None:
                return q
        time.sleep(0.05)
    raise AssertionError('neither the run nor the foreign graph ended within %.0f s' % timeout)


# Sim seconds: more than the graph runs within the test's timeout on any machine, so a
# foreign graph however slow to start looks for other graphs while this one runs. Neither
# outcome runs it to the end.
LONG = 3600


@pytest.mark.timeout(300)
@pytest.mark.parametrize('mode,foreign', [([], 'plant'), (['--composed'], 'composed')],
                         ids=['multi-process', 'composed'])
def test_foreign_graph_joining_the_domain_stops_the_run(mode, foreign, tmp_path, ros_env):
    """
    A foreign graph never reaches the bag: the run stops, or the foreign graph refuses.

    A lone node started by hand (multi-process case) is seen by the clock and
    the run stops. A whole foreign graph (composed case) has its own clock,
    which also looks for another graph before its first tick: whichever clock
    sees the other first stops. When the foreign one refuses, this run is then
    stopped by SIGTERM, as a user would stop it. Either way the bag holds only
    this graph's ticks.
    """
    ref, bag = str(tmp_path / 'ref'), str(tmp_path / 'g')
    p = start(['launch', '--bag', bag, '--duration', str(LONG), '--quiet'] + mode, ros_env)
    intruder = None
    try:
        wait_for_ticks(p, 1000)
        intruder = _foreign(ros_env, tmp_path, foreign)
        refused = _first_to_end([p, intruder], 200) is intruder
        if refused:
            p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=120)
    finally:
        for q in (p, intruder):
            if q is not None and q.poll() is None:
                os.killpg(q.pid, signal.SIGKILL)
                q.wait()
    assert 'Traceback' not in err
    run = Run(bag)   # closed, and what it holds is said
    closed, n = bag_holds(bag, run.config['controller']['observers'])
    assert closed
    # The reference loop's first ticks do not depend on the duration: run as many as needed.
    rosmotor(['reference', '--bag', ref, '--duration', '%.3f' % ((n + 2) / 1000.0),
              '--quiet'], ros_env)
    # A stop may come between the messages of a tick, which the bag then keeps.
    _assert_prefix_of(ref, bag, n, partial=True)
    assert 1000 <= n < LONG * 1000
    assert 'holds %d complete ticks' % n in err, err
    found = 'another graph runs in ROS_DOMAIN_ID=%s' % ros_env['ROS_DOMAIN_ID']
    if refused:
        # The foreign clock saw this graph before its first tick and refused to start.
        log = (tmp_path / 'foreign.log').read_text()
        assert foreign == 'composed', log
        assert intruder.returncode == EXIT_FOREIGN_GRAPH, log
        assert found in log
        assert p.returncode == 128 + signal.SIGTERM, err
        assert 'launch: stopped at tick' in err, err
        return
    assert p.returncode == 1, err
    assert found in err, err


def _stamped(msg, k):
    """``msg`` with its stamp at tick ``k`` (1 ms ticks)."""
    stamp = msg.clock if hasattr(msg, 'clock') else msg.header.stamp
    stamp.sec, stamp.nanosec = divmod(k * 1000000, 10 ** 9)
    return msg


def _ns(stamp):
    return stamp.sec * 10 ** 9 + stamp.nanosec


@pytest.fixture
def ros_context(domain):
    """A private rclpy Context in this test's domain."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(domain))
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def _spin_until(ex, cond, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.1)
    return cond()


@pytest.mark.timeout(60)
def test_a_plant_does_not_step_on_another_graphs_clock(ros_context):
    """
    A /clock tick beyond the next one is another graph's: a plant never steps on it.

    A foreign graph that joins a running one hears that graph's clock (its
    history too), before its own tick 0 or after it. Stepping on it, its plant
    would run ahead of its own clock and publish states and measurements for
    the running graph's ticks.
    """
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rosgraph_msgs.msg import Clock
    from rosmotor.nodes.base import LOCKSTEP_QOS
    from rosmotor.nodes.plant import PlantNode
    from sensor_msgs.msg import JointState
    ctx = ros_context
    plant = PlantNode(context=ctx)
    probe = rclpy.create_node('clock_probe', context=ctx)
    got = []
    probe.create_subscription(JointState, '/plant/measurement',
                              lambda m: got.append(_ns(m.header.stamp)), LOCKSTEP_QOS)
    clock = probe.create_publisher(Clock, '/clock', LOCKSTEP_QOS)
    torque = probe.create_publisher(JointState, '/controller/torque', LOCKSTEP_QOS)
    ex = EventsExecutor(context=ctx)
    ex.add_node(plant)
    ex.add_node(probe)
    try:
        for k in (5000, 5001, 0):     # another graph's history, then this graph's tick 0
            clock.publish(_stamped(Clock(), k))
        assert _spin_until(ex, lambda: got)
        assert got == [0]
        assert plant.clock_seen == 0 and plant.next == 1 and plant.foreign_clock
        # The other graph's clock goes on past this one's tick 0; this graph's tick 1 follows.
        u = _stamped(JointState(), 0)
        u.effort = [0.5]
        torque.publish(u)
        for k in (5002, 5003, 1):
            clock.publish(_stamped(Clock(), k))
        assert _spin_until(ex, lambda: len(got) == 2)
        assert got == [0, 1000000]
        assert plant.clock_seen == 1 and plant.next == 2
    finally:
        ex.shutdown()
        plant.destroy_node()
        probe.destroy_node()


@pytest.mark.timeout(60)
@pytest.mark.parametrize('topic', ['/controller/torque', '/ii_observer/estimate',
                                   '/recorder/progress'])
def test_a_clock_that_hears_outputs_ahead_of_it_stops(ros_context, topic):
    """
    An output stamped after the clock's own tick is another graph's: the clock stops.

    This graph's nodes answer only the tick the clock has published. A clock
    starting in a domain where a graph runs hears that graph's outputs (their
    transient-local history) before discovery shows the second graph.
    """
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rosgraph_msgs.msg import Clock
    from rosmotor.nodes.base import LOCKSTEP_QOS, RosmotorNode, spin
    from rosmotor.nodes.sim_clock import SimClockNode
    from sensor_msgs.msg import JointState
    ctx = ros_context
    node = SimClockNode(context=ctx)
    probe = rclpy.create_node('output_probe', context=ctx)
    msg = Clock() if topic == '/recorder/progress' else JointState()
    probe.create_publisher(type(msg), topic, LOCKSTEP_QOS).publish(_stamped(msg, 7000))
    ex = EventsExecutor(context=ctx)
    ex.add_node(probe)
    deadline = time.monotonic() + 30.0
    try:
        spin([node], until=lambda: node.done or time.monotonic() > deadline, executor=ex)
        assert node.done and node.exit_code == EXIT_FOREIGN_GRAPH
        assert node.k <= 0 and node.got == 0
    finally:
        RosmotorNode.failed = False
        ex.shutdown()
        node.destroy_node()
        probe.destroy_node()
