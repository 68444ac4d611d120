"""
Edges a hostile user or a scheduler meets: SIGTERM, bad input, claims out of range.

SIGTERM is sent to the PID of the process the test started; the bag must then be
closed (``bag info`` exits 0, rosbags reads it) and the exit code be 143.
"""
import glob
import os
import queue
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

from graphutil import BIN, rosmotor, running
from rosmotor.wire.bag import read_raw, run_info


def _wait_until(cond, proc, timeout, what):
    # Polls a condition (not a sleep standing in for it); the process must still run.
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return
        assert proc.poll() is None, 'ended before %s: %s' % (what, proc.communicate())
        time.sleep(0.05)
    raise AssertionError('no %s within %.0f s' % (what, timeout))


def _mcap_size(bag):
    files = glob.glob(os.path.join(str(bag), '*.mcap'))
    return os.path.getsize(files[0]) if files else 0


def _grows(bag):
    # The MCAP file grew past its header: whole chunks of ticks are being written.
    first = []

    def cond():
        size = _mcap_size(bag)
        if size and not first:
            first.append(size)
        return bool(first) and size > first[0]
    return cond


def _assert_closed(bag, env, ticks_at_least=1):
    info = rosmotor(['bag', 'info', str(bag)], env)
    assert 'NOT CLOSED' not in info.stdout.upper(), info.stdout
    assert os.path.isfile(os.path.join(str(bag), 'metadata.yaml'))
    raw = read_raw(str(bag))
    n = len(raw['/plant/state'])
    assert n >= ticks_at_least
    return n


def _sigterm(args, bag, env, label):
    """
    Start ``args``, SIGTERM it once its bag grows; check its last line and exit code.

    Returns the ticks of the closed bag.
    """
    with running(args, env) as p:
        _wait_until(_grows(bag), p, 180, 'bag growing')
        os.kill(p.pid, signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 143, (out, err)
    last = err.strip().splitlines()[-1]
    assert last.startswith('%s: stopped by SIGTERM; bag %s holds' % (label, bag)), err
    n = _assert_closed(bag, env)
    assert last.endswith(' %d complete ticks' % n), last
    return n


@pytest.mark.timeout(240)
def test_sigterm_closes_the_reference_bag(tmp_path, ros_env):
    bag = tmp_path / 'ref'
    n = _sigterm(['reference', '--duration', '3000', '--bag', str(bag)], bag, ros_env,
                 'reference')
    assert n < 3000000


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_sigterm_closes_the_replay_bag_and_removes_its_directory(tmp_path, ros_env):
    src, out = tmp_path / 'src', tmp_path / 'out'
    rosmotor(['reference', '--duration', '30', '--quiet', '--bag', str(src)], ros_env)
    tmp = tmp_path / 'tmp'
    tmp.mkdir()
    n = _sigterm(['replay', str(src), '--observer', 'ii_observer', '--bag', str(out)], out,
                 dict(ros_env, TMPDIR=str(tmp)), 'replay')
    assert n < 30000
    assert run_info(str(out))['observer'] == 'ii_observer'
    assert not glob.glob(str(tmp / 'rosmotor-replay-*'))


@pytest.fixture(scope='module')
def short_bag(tmp_path_factory):
    """
    A 0.5 s reference bag to replay.
    """
    bag = tmp_path_factory.mktemp('short') / 'bag'
    r = subprocess.run([BIN, 'reference', '--duration', '0.5', '--quiet', '--bag', str(bag)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return str(bag)


def _one_line(r, code, *words):
    assert r.returncode == code, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.mark.timeout(120)
@pytest.mark.parametrize('value', ['abc', '999', '-1', '1.5', '08', '0227'])
def test_a_bad_ros_domain_id_is_refused_in_one_line(value, short_bag, tmp_path, ros_env):
    env = dict(ros_env, ROS_DOMAIN_ID=value)
    for args in (['launch', '--duration', '0.1', '--bag', str(tmp_path / 'g')],
                 ['replay', short_bag, '--rate', '0', '--wait', '0'],
                 ['replay', short_bag, '--observer', 'ii_observer', '--bag',
                  str(tmp_path / 'r')],
                 ['param', 'set', '/controller', 'active_observer', 'sm_observer']):
        r = rosmotor(args, env, check=False, timeout=60)
        _one_line(r, 2, 'ROS_DOMAIN_ID=%r' % value, 'unset it')
    assert not os.path.exists(str(tmp_path / 'g')) and not os.path.exists(str(tmp_path / 'r'))


@pytest.mark.timeout(30)
def test_a_lease_never_hands_out_the_domain_of_a_graph_that_still_runs(tmp_path, monkeypatch):
    # A graph can outlive the lease it was started in (a SIGKILLed Dask worker's launch).
    from rosmotor.graph import domains
    monkeypatch.setattr(tempfile, 'tempdir', str(tmp_path))
    others = [i for i in domains.DOMAIN_RANGE if i != 7]
    graph = domains.hold_graph(7)
    try:
        with pytest.raises(RuntimeError, match='no free ROS_DOMAIN_ID'):
            domains.lease(exclude=others)
    finally:
        graph.release()
    held = domains.lease(exclude=others)
    try:
        assert held.domain_id == 7
        domains.hold_graph(7).release()   # the probe left the graph lock free
    finally:
        held.release()


@pytest.mark.timeout(120)
def test_a_refused_reestimation_leaves_no_directory_behind(short_bag, tmp_path, ros_env, domain):
    # Another graph holds the user's domain: replay --observer is refused before it starts.
    tmp = tmp_path / 'tmp'
    tmp.mkdir()
    env = dict(ros_env, TMPDIR=str(tmp))
    holder = subprocess.Popen(
        [sys.executable, '-c', 'import sys; from rosmotor.graph import domains; '
         'lease = domains.hold_graph(%d); print("held", flush=True); sys.stdin.read()'
         % domain], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == 'held'
        r = rosmotor(['replay', short_bag, '--observer', 'ii_observer', '--bag',
                      str(tmp_path / 'out')], env, check=False, timeout=60)
        _one_line(r, 2, 'ROS_DOMAIN_ID=%d is in use' % domain)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    assert not glob.glob(str(tmp / 'rosmotor-replay-*'))
    assert not os.path.exists(str(tmp_path / 'out'))


@pytest.mark.timeout(120)
@pytest.mark.parametrize('wait', ['nan', '-1', 'inf'])
def test_replay_wait_must_be_finite_and_not_negative(wait, short_bag, ros_env):
    r = rosmotor(['replay', short_bag, '--rate', '0', '--wait', wait], ros_env, check=False,
                 timeout=60)
    _one_line(r, 2, '--wait', 'finite number >= 0')


@pytest.mark.timeout(60)
def test_bag_info_on_a_directory_that_is_no_bag_says_what_it_is(tmp_path, ros_env):
    empty, mcap_only = tmp_path / 'empty', tmp_path / 'only'
    empty.mkdir()
    mcap_only.mkdir()
    (mcap_only / 'x.mcap').write_bytes(b'')
    line = _one_line(rosmotor(['bag', 'info', str(empty)], ros_env, check=False), 2,
                     str(empty), 'empty directory')
    assert 'bag info' not in line
    line = _one_line(rosmotor(['bag', 'info', str(mcap_only)], ros_env, check=False), 2,
                     str(mcap_only), 'no metadata.yaml', 'not a rosmotor bag')
    assert 'bag info' not in line


@pytest.fixture(scope='module')
def plugin_site(tmp_path_factory):
    """
    The example plugin (``hg_observer``) installed into a directory of its own.
    """
    target = tmp_path_factory.mktemp('plugin') / 'site'
    example = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                           'examples', 'rosmotor_hg_observer')
    r = subprocess.run([sys.executable, '-m', 'pip', 'install', '-q', '--no-deps',
                        '--no-build-isolation', '--disable-pip-version-check', '--target',
                        str(target), example], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return str(target)


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_reestimating_needs_only_the_observer_being_rerun(plugin_site, tmp_path, ros_env):
    # Recorded with the plugin active and I&I as standby; the plugin is then gone.
    src, out = str(tmp_path / 'src'), str(tmp_path / 'out')
    rosmotor(['reference', '--observer', 'hg_observer', '--noise', '3e-4', '--duration', '1',
              '--quiet', '--bag', src], dict(ros_env, PYTHONPATH=plugin_site))
    gone = dict(ros_env, PYTHONPATH='')
    rosmotor(['replay', src, '--observer', 'ii_observer', '--quiet', '--bag', out], gone)
    a, b = read_raw(src), read_raw(out)
    assert len(b['/ii_observer/estimate']) == 1000
    for topic in ('/ii_observer/estimate', '/ii_observer/parameters'):
        assert list(a[topic]) == list(b[topic]), topic
    assert run_info(out)['config']['controller']['observers'] == [
        'ii_observer', 'sm_observer', 'hg_observer']
    # The missing plugin itself cannot be re-run: one line.
    r = rosmotor(['replay', src, '--observer', 'hg_observer', '--bag', str(tmp_path / 'x')],
                 gone, check=False)
    assert r.returncode == 2 and 'hg_observer' in r.stderr and 'Traceback' not in r.stderr


@pytest.mark.timeout(300)
def test_compare_of_a_bag_whose_plugin_is_gone_writes_the_report(plugin_site, tmp_path):
    # A colleague's bag: recorded with the plugin active, compared where it is not installed.
    src, out = str(tmp_path / 'src'), tmp_path / 'cmp'
    rosmotor(['reference', '--observer', 'hg_observer', '--duration', '0.5', '--quiet',
              '--bag', src], dict(os.environ, PYTHONPATH=plugin_site))
    r = rosmotor(['compare', src, '--out', str(out), '--window', '0.1'],
                 dict(os.environ, PYTHONPATH=''))
    assert 'Traceback' not in r.stderr
    assert (out / 'report.html').stat().st_size > 0
    assert 'hg_observer' in (out / 'report.md').read_text()


def test_an_observer_that_is_not_installed_gets_a_colour_of_the_palette():
    from rosmotor.observers import registry
    c = registry.colour('nowhere_observer')
    assert c in registry._PALETTE and c == registry.colour('nowhere_observer')


@pytest.mark.timeout(120)
@pytest.mark.parametrize('duration', ['1e9', '1e300'])
@pytest.mark.parametrize('command', ['reference', 'launch', 'paper'])
def test_a_bag_that_cannot_fit_is_refused_before_tick_0(command, duration, tmp_path, ros_env):
    out = tmp_path / 'out'
    where = ['--out', str(out)] if command == 'paper' else ['--bag', str(out)]
    r = rosmotor([command, '--duration', duration] + where, ros_env, check=False, timeout=60)
    _one_line(r, 4, 'sim_clock.duration %g s' % float(duration), 'would take at least',
              'free', str(tmp_path))
    assert not out.exists()


def test_the_least_bag_size_is_below_a_real_bag(tmp_path):
    from rosmotor import config
    from rosmotor.cli.diskspace import bag_bytes_at_least
    from rosmotor.sim.reference import run_to_bag
    cfg = config.load(None, [('sim_clock.duration', 3.0), ('plant.noise', 0.0)])
    run_to_bag(cfg, str(tmp_path / 'b'))
    size = sum(f.stat().st_size for f in (tmp_path / 'b').iterdir())
    least = bag_bytes_at_least(cfg)
    assert 0.5 * size < least < size


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_paper_off_a_terminal_prints_progress_while_a_run_goes(tmp_path, ros_env):
    lines = queue.Queue()
    p = subprocess.Popen([BIN, 'paper', '--duration', '60', '--jobs', '1', '--no-extras',
                          '--out', str(tmp_path / 'p')], env=ros_env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        threading.Thread(target=lambda: [lines.put(x) for x in p.stderr], daemon=True).start()
        seen = []
        t_end = time.monotonic() + 200
        while time.monotonic() < t_end:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                assert p.poll() is None, seen
                continue
            seen.append(line)
            assert ' done in ' not in line, 'no progress line before a run ended: %s' % seen
            m = re.match(r'paper: ii_observer-noise0 t = ([0-9.]+) / 60\.0 s \(0 of 6 runs '
                         r'done\)$', line.strip())
            if m and float(m.group(1)) > 0.0:
                break
        else:
            raise AssertionError('no progress line within 200 s: %s' % seen)
    finally:
        # Ctrl-C: paper stops its launch, which closes its bag.
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=90)
    assert code == 130


@pytest.fixture(scope='module')
def short_paper_metrics():
    """
    Metrics of the paper's runs shortened to 2 s (reference loop).
    """
    from graphutil import simulated_run
    from rosmotor.analysis.metrics import run_metrics
    from rosmotor.analysis.report import paper_configs
    return [run_metrics(simulated_run(cfg, name))
            for name, cfg in paper_configs(overrides=[('sim_clock.duration', 2.0)])]


def test_claims_are_not_judged_on_runs_shorter_than_the_paper(short_paper_metrics):
    from rosmotor.analysis import claims
    rows = claims.table(short_paper_metrics)
    assert len(rows) == 18
    assert claims.evaluate(short_paper_metrics) == []
    for r in rows:
        assert (r['judged'], r['holds'], r['verdict']) == (False, None, 'not judged'), r
        assert r['window'] == (10.0, 150.0)
        assert r['observed'].startswith('not judged: the run'), r['observed']
        assert 'end at t = 2 s' in r['observed'] or 'ends at t = 2 s' in r['observed']
    text = claims.summary(rows)
    assert text.startswith('No claim is judged on these runs. 18 not judged')
    assert 'ii_tracking_noise' in text and 'sm_theta2_noisy' in text


def test_a_claim_is_judged_when_its_own_runs_cover_the_window(short_paper_metrics):
    # Only I&I's runs long enough: its claims are judged, those that need SM are not.
    from rosmotor.analysis import claims
    ms = [dict(m, duration=150.0) if m['observer'] == claims.II else m
          for m in short_paper_metrics]
    rows = {r['id']: r for r in claims.table(ms)}
    judged = {i for i, r in rows.items() if r['judged']}
    assert judged == {'ii_tracking_noise', 'ii_noise', 'ii_perfect', 'ii_perfect_noisy',
                      'ii_torque_noise', 'ii_theta1_noise-free', 'ii_theta2_noise-free',
                      'ii_theta1_noisy', 'ii_theta2_noisy'}
    for i in judged:
        assert isinstance(rows[i]['holds'], bool)
        assert rows[i]['verdict'] == ('holds' if rows[i]['holds'] else 'differs')
    assert rows['ii_beats_sm_noisy']['observed'].startswith('not judged: the run ends at '
                                                            't = 2 s')
    assert [r['id'] for r in claims.evaluate(ms)] == [i for i in rows if i in judged]
    assert claims.summary(list(rows.values())).startswith(
        '%d of 9 claims hold on these runs. 9 not judged'
        % sum(rows[i]['holds'] for i in judged))
