"""A full 150 s paper run through the graph: every tick recorded, memory flat."""
import os

import pytest

from graphutil import children, rosmotor, running, wait_for_ticks
from rosmotor.wire import msgs
from rosmotor.wire.bag import read_raw
from rosmotor.wire.baginfo import integrity

N = 150000


def _rss_kb(pid):
    with open('/proc/%d/status' % pid) as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    raise AssertionError('no VmRSS for %d' % pid)


@pytest.mark.slow
@pytest.mark.graph
@pytest.mark.timeout(1200)
def test_full_paper_run_every_tick_and_flat_memory(tmp_path, ros_env):
    """150,000 messages per lockstep topic, stamps k*dt, the graph's memory does not grow."""
    bag = str(tmp_path / 'full')
    args = ['launch', '--composed', '--bag', bag, '--noise', '3e-4', '--quiet']
    with running(args, ros_env) as p:
        wait_for_ticks(p, 15000, timeout=300)
        (graph,) = children(p.pid)
        early = _rss_kb(graph)
        wait_for_ticks(p, 140000, timeout=900)
        late = _rss_kb(graph)
        out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    # Streaming: nothing per tick is kept. 125,000 ticks of leaked 100-byte objects
    # would already add 12 MB.
    assert late - early < 12 * 1024, 'RSS grew from %d kB to %d kB' % (early, late)
    topics = [t.name for t in msgs.topics(['ii_observer', 'sm_observer']) if t.lockstep]
    n, problems, ended = integrity(read_raw(bag), 1000000, topics)
    assert (n, problems, ended) == (N, [], {})
    info = rosmotor(['bag', 'info', bag], ros_env)
    assert 'ticks 0..149999, no gaps' in info.stdout
    assert os.path.getsize(os.path.join(bag, 'full.mcap')) < 200 * 1024 * 1024
