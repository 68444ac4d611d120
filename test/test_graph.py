"""The node graph over real DDS reproduces the reference loop bit for bit."""
import os

import pytest

from graphutil import assert_same_bag, rosmotor, running, start, swap_then_stop, swapped_at, \
    wait_for_ticks
from rosmotor.wire import msgs
from rosmotor.wire.bag import Run
from rosmotor.wire.baginfo import integrity

pytestmark = pytest.mark.graph
RUN = ['--observer', 'ii_observer', '--noise', '3e-4', '--duration', '3', '--quiet']


@pytest.fixture(scope='module')
def reference_bag(tmp_path_factory):
    bag = str(tmp_path_factory.mktemp('ref') / 'bag')
    rosmotor(['reference', '--bag', bag] + RUN, dict(os.environ))
    return bag


@pytest.mark.timeout(300)
def test_two_concurrent_launches_equal_reference(reference_bag, tmp_path, ros_env):
    """Two launches at once (own domains) both equal the reference: no cross-talk."""
    from rosmotor.graph.domains import child_env, lease
    other = lease(exclude=(int(ros_env['ROS_DOMAIN_ID']),))
    try:
        env2 = child_env(other.domain_id)
        a, b = str(tmp_path / 'a'), str(tmp_path / 'b')
        pa = start(['launch', '--bag', a] + RUN, ros_env)
        pb = start(['launch', '--bag', b] + RUN, env2)
        for p in (pa, pb):
            out, err = p.communicate(timeout=240)
            assert p.returncode == 0, err
    finally:
        other.release()
    assert_same_bag(reference_bag, a)
    assert_same_bag(a, b)


@pytest.mark.timeout(300)
def test_composed_equals_reference(reference_bag, tmp_path, ros_env):
    bag = str(tmp_path / 'c')
    r = rosmotor(['launch', '--composed', '--bag', bag] + RUN, ros_env)
    assert 'composed' in r.stdout
    assert_same_bag(reference_bag, bag)


@pytest.mark.timeout(300)
def test_scheduled_swap_equals_reference(tmp_path, ros_env):
    swap = ['--param', 'controller.swap_schedule=1.0:sm_observer, 2.0:ii_observer']
    ref, bag = str(tmp_path / 'ref'), str(tmp_path / 'g')
    rosmotor(['reference', '--bag', ref] + RUN + swap, ros_env)
    rosmotor(['launch', '--bag', bag] + RUN + swap, ros_env)
    assert_same_bag(ref, bag)
    run = Run(bag)
    assert [s for _, s in run.strings('/controller/active_observer')] == [
        'ii_observer', 'sm_observer', 'ii_observer']
    assert [t for t, _ in run.strings('/controller/active_observer')] == [
        0, 1000000000, 2000000000]


@pytest.mark.timeout(300)
def test_live_swap_is_recorded_and_bad_names_refused(tmp_path, ros_env):
    """
    `rosmotor param set` swaps the observer mid-run; an unknown name is refused.

    The run is far longer than the test: it is stopped by Ctrl-C once the swap is
    recorded and 500 ticks have run after it, however long each command took.
    """
    bag = str(tmp_path / 'live')
    with running(['launch', '--bag', bag, '--duration', '3600', '--quiet'], ros_env) as p:
        bad = rosmotor(['param', 'set', '/controller', 'active_observer', 'kalman'], ros_env,
                       timeout=60, check=False)
        assert bad.returncode != 0
        assert 'kalman' in bad.stderr and 'must be one of' in bad.stderr
        assert 'Traceback' not in bad.stderr
        wrong = rosmotor(['param', 'set', '/controller', 'alpha1', '2.0'], ros_env,
                         timeout=60, check=False)
        assert wrong.returncode != 0 and 'read-only' in wrong.stderr.lower()
        wait_for_ticks(p, 100)    # a swap asked for before tick 0 is refused
        out, err = swap_then_stop(p, ros_env, 'sm_observer')
    assert p.returncode == 130, err
    run, k, n = swapped_at(bag, 'ii_observer', 'sm_observer')
    assert k >= 100
    # The unknown name did not disturb the run: every tick of every topic is there.
    lockstep = [t.name for t in msgs.topics(['ii_observer', 'sm_observer']) if t.lockstep]
    assert integrity(run.raw, 1000000, lockstep) == (n, [], {})
    assert 'holds %d complete ticks' % n in err, err
