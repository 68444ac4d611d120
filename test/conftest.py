"""
Shared fixtures: DDS stays on loopback, every graph test gets its own domain.

The run as a whole: each pytest-xdist worker holds a ROS domain of its own for its
in-process rclpy, every test run compiles into one cache of its own, warmed once
before the first test (:mod:`warmup`), and the fast tier (``-m fast``) is the set of
modules listed in :data:`FAST_MODULES` minus any test that starts a node or a graph, or
needs many runs first.
"""
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

# Every rclpy process of the suite (this one and its children) is localhost-only.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

#: The modules of the fast tier (``./scripts/test --fast``): the math, the wire format, the
#: config, the CLI's refusals and the analysis. Their tests that use a ROS domain or a
#: fixture of many runs, or are marked ``graph`` or ``slow``, stay out of it.
FAST_MODULES = frozenset((
    'test_config', 'test_convergence', 'test_core', 'test_ekf', 'test_fastread', 'test_msgs',
    'test_observers', 'test_oracle', 'test_progress', 'test_refusals', 'test_style',
    'test_sweep', 'test_trace', 'test_compare', 'test_fastpath', 'test_reference_bag',
    'test_bag_crc',
))
#: Fixtures that mean a test runs on DDS, or needs many runs or a full disk first.
_HEAVY_FIXTURES = frozenset(('domain', 'ros_env', 'ros_context', 'bags', 'compared',
                             'small_disk', 'recorded', 'independent'))
#: The modules that take longest (seconds, from a run with ``--durations=0``), started
#: first: with a whole module to a worker, a long one started last would run on alone.
#: A hint only; modules not listed start after these, in their usual order.
LONGEST_FIRST = {
    'test_faults': 347, 'test_ros2cli': 329, 'test_failed_runs': 263, 'test_long': 191,
    'test_compare': 179, 'test_bench': 210, 'test_jit_cache': 172, 'test_dask': 162,
    'test_plugin': 162, 'test_oracle': 160, 'test_graph': 143, 'test_edges': 143, 'test_live': 141,
    'test_sweep': 141, 'test_html_report': 130, 'test_crosstalk': 109, 'test_reference_bag': 100,
    'test_observers': 96, 'test_ekf': 95, 'test_plugin_faults': 90, 'test_disk_full': 87,
    'test_bags': 86, 'test_colcon': 79, 'test_hosts': 125, 'test_refusals': 60,
    'test_python_fallback': 45, 'test_fastpath': 32, 'test_trace': 30,
}
#: Set by the master process: the run's own compiled cache, removed at its end.
_OWN_CACHE = 'ROSMOTOR_TEST_OWN_CACHE'


def _is_worker(config):
    return hasattr(config, 'workerinput')


def _warm():
    # The fast tier (ROSMOTOR_TEST_WARMUP=0) keeps the user's cache: it starts no node, and
    # its in-process compiles are warm from one run to the next.
    return os.environ.get('ROSMOTOR_TEST_WARMUP', '1') != '0'


def _hear_sigint():
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def pytest_configure(config):
    # The tests stop their commands with SIGINT, as a terminal's Ctrl-C: those must hear it
    # even when the suite itself was started with SIGINT ignored (a shell's background job,
    # nohup), which every child would inherit.
    _hear_sigint()
    if _is_worker(config):
        # Each worker's own domain, for the rclpy of its own process and as the one that
        # the `domain` fixture never hands out; tests that start graphs lease further ones.
        from rosmotor.graph.domains import lease
        held = lease(exclude=(int(os.environ.get('ROS_DOMAIN_ID', '0') or 0),))
        config._rosmotor_domain = held
        os.environ['ROS_DOMAIN_ID'] = str(held.domain_id)
        return
    if not os.environ.get('ROSMOTOR_CACHE_DIR') and _warm():
        # One compiled cache for the whole run, shared by every worker and every node
        # process the tests start (the tests of the cache itself set their own).
        os.environ['ROSMOTOR_CACHE_DIR'] = tempfile.mkdtemp(prefix='rosmotor-test-cache-')
        os.environ[_OWN_CACHE] = os.environ['ROSMOTOR_CACHE_DIR']


def pytest_unconfigure(config):
    if _is_worker(config):
        config._rosmotor_domain.release()
    elif os.environ.get(_OWN_CACHE):
        shutil.rmtree(os.environ.pop(_OWN_CACHE), ignore_errors=True)


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    """
    Warm the run's compiled cache before any test (or worker) starts.
    """
    config = session.config
    if _is_worker(config) or not _warm():
        return
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, os.path.join(ROOT, 'test', 'warmup.py')],
                       capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        raise pytest.UsageError('test/warmup.py failed (exit %d):\n%s%s'
                                % (r.returncode, r.stdout, r.stderr))
    config._rosmotor_warmup = time.monotonic() - t0


def pytest_report_header(config):
    if _is_worker(config):
        return None
    return 'rosmotor: compiled cache %s' % os.environ.get('ROSMOTOR_CACHE_DIR', '(default)')


def _module(item):
    return item.module.__name__.rsplit('.', 1)[-1] if getattr(item, 'module', None) else ''


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -LONGEST_FIRST.get(_module(item), 0))    # a stable sort
    for item in items:
        module = _module(item)
        heavy = item.get_closest_marker('graph') or item.get_closest_marker('slow')
        if module in FAST_MODULES and not heavy \
                and not _HEAVY_FIXTURES & set(getattr(item, 'fixturenames', ())):
            item.add_marker(pytest.mark.fast)


def pytest_terminal_summary(terminalreporter, config):
    warm = getattr(config, '_rosmotor_warmup', None)
    if warm is not None:
        terminalreporter.write_line('rosmotor: compiled cache warmed in %.1f s before the '
                                    'first test' % warm)


def _sigint_masks():
    # Whether this process ignores or blocks SIGINT, as the kernel has it (C code can set
    # either without Python knowing); a child inherits both across exec.
    bit = 1 << (int(signal.SIGINT) - 1)
    out = {}
    with open('/proc/self/status') as f:
        for line in f:
            key = line.split(':')[0]
            if key in ('SigIgn', 'SigBlk'):
                out[key] = bool(int(line.split()[1], 16) & bit)
    return out


@pytest.fixture(autouse=True)
def _sigint_as_it_was(request):
    """
    Every test starts with SIGINT heard, so that the commands it starts stop on Ctrl-C.

    A test whose code leaves SIGINT ignored or blocked in this worker would otherwise pass
    that on to every process the later tests start: it is restored, and the test is named.
    """
    yield
    left = {k for k, v in _sigint_masks().items() if v}
    handler = signal.getsignal(signal.SIGINT)
    if left or handler is not signal.default_int_handler:
        _hear_sigint()
        import warnings
        warnings.warn('%s left SIGINT %s in the worker; restored' % (
            request.node.nodeid, ', '.join(sorted(left)) or 'handled by %r' % (handler,)))


@pytest.fixture
def domain():
    """
    A ROS_DOMAIN_ID held for this test only.
    """
    from rosmotor.graph.domains import lease
    held = lease(exclude=(int(os.environ.get('ROS_DOMAIN_ID', '0')),))
    yield held.domain_id
    held.release()


@pytest.fixture
def ros_env(domain):
    """
    Environment for child processes of this test (localhost-only, own domain).
    """
    from rosmotor.graph.domains import child_env
    return child_env(domain)


@pytest.fixture
def rosmotor_bin():
    """
    Path of the installed ``rosmotor`` executable of this environment.
    """
    path = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    assert os.path.exists(path), 'rosmotor is not installed in %s' % sys.prefix
    return path
