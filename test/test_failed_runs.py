"""
A run that fails part-way leaves a bag marked failed, holding every tick computed before.

The plugin case uses a throw-away observer package, installed into a temporary
directory that only the child processes see (PYTHONPATH), with test/pluginutil.py:
its advance() raises on the step to tick 500.
"""
import json
import os
import re
import subprocess
import sys

from pluginutil import install, one_plugin, write_plugin
import pytest
from rosbags.rosbag2 import Reader
import yaml

from rosmotor import config
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagWriter, FAILED, read_raw, RUN_FILE, run_info
from rosmotor.wire.baginfo import bag_info, failure_note

OBSERVERS = ['ii_observer', 'sm_observer']
ROSMOTOR = os.path.join(os.path.dirname(sys.executable), 'rosmotor')

PLUGIN = '''
"""An observer whose step to tick 500 raises (plain Python: numba is not asked)."""
from rosmotor.observers.base import Observer


def boom_advance(x, p, t0, y_prev, u_prev, x2_prev, dt, substeps):
    if int(round(t0 / dt)) + 1 == 500:
        raise RuntimeError('boom on the step to tick 500')


def boom_output(k, x, p, y, est):
    est[0], est[1], est[2], est[3] = y, 0.0, 0.4, 1.0


class BoomObserver(Observer):
    """Holds its initial estimate; fails on the step to tick 500."""

    label = 'BOOM'
    states = ('xh1', 'xh2')
    parameters = {}
    advance_state = staticmethod(boom_advance)
    output = staticmethod(boom_output)

    def params(self, c):
        return (0.0,)

    def initial(self, c):
        return (0.0, 0.0)
'''


@pytest.fixture(scope='module')
def plugin_env(tmp_path_factory):
    src = write_plugin(str(tmp_path_factory.mktemp('boom_src')), 'rosmotor-boom-observer',
                       ['boom_observer = obs:BoomObserver'], body=PLUGIN)
    site = install([src], str(tmp_path_factory.mktemp('boom')))
    return dict(os.environ, PYTHONPATH=site['rosmotor-boom-observer'])


NAN_PLUGIN = '''
"""An observer that writes NaN into its state on the step to tick 50."""
from rosmotor.observers.base import Observer


def nan_advance(x, p, t0, y_prev, u_prev, x2_prev, dt, substeps):
    x[0] = y_prev
    if int(round(t0 / dt)) + 1 == 50:
        x[1] = float('nan')


def nan_output(k, x, p, y, est):
    est[0], est[1], est[2], est[3] = y, x[1], 0.4, 1.0


class NanObserver(Observer):
    """Follows y with zero velocity; its velocity turns NaN on the step to tick 50."""

    label = 'NAN'
    states = ('xh1', 'xh2')
    parameters = {}
    advance_state = staticmethod(nan_advance)
    output = staticmethod(nan_output)

    def params(self, c):
        return (0.0,)

    def initial(self, c):
        return (0.0, 0.0)
'''


@pytest.fixture(scope='module')
def nan_env(tmp_path_factory):
    return one_plugin(tmp_path_factory, 'rosmotor-nan-observer',
                      'nan_observer = obs:NanObserver', NAN_PLUGIN)


@pytest.fixture(scope='module')
def nan_reference(nan_env, tmp_path_factory):
    """The reference run of the NaN observer: its bag and why it failed."""
    bag = str(tmp_path_factory.mktemp('nan_ref') / 'bag')
    r = subprocess.run([ROSMOTOR, 'reference', '--observer', 'nan_observer', '--duration',
                        '1', '--bag', bag, '--quiet'], env=dict(os.environ, **nan_env),
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 3, r.stderr
    return bag, run_info(bag)[FAILED]


@pytest.mark.graph
@pytest.mark.timeout(300)
@pytest.mark.parametrize('mode', ['composed', 'multi-process'])
def test_a_graph_run_whose_observer_diverges_leaves_a_failed_bag(nan_env, nan_reference, mode,
                                                                 ros_env, tmp_path):
    ref_bag, why = nan_reference
    assert why.startswith('nan_observer diverged at tick 50 (t = 0.05 s): '), why
    env = dict(ros_env, **nan_env)
    bag = str(tmp_path / 'bag')
    r = subprocess.run([ROSMOTOR, 'launch', '--observer', 'nan_observer', '--duration', '1',
                        '--bag', bag, '--quiet'] + (['--composed'] if mode == 'composed' else []),
                       env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 1, r.stderr
    assert 'Traceback' not in r.stderr
    assert _lines(r.stderr)[-2].endswith(
        '; bag %s closed marked failed, with the 50 tick(s) computed before' % bag), r.stderr
    # Marked as the reference marks it, with the ticks the reference computed.
    assert run_info(bag)[FAILED] == why
    with open(os.path.join(bag, 'metadata.yaml'), encoding='utf-8') as f:
        custom = yaml.safe_load(f)['rosbag2_bagfile_information']['custom_data']
    assert custom['rosmotor_failed'] == why
    raw, ref = read_raw(bag), read_raw(ref_bag)
    assert len(raw['/clock']) == len(ref['/clock']) == 50
    assert raw['/nan_observer/estimate'] == ref['/nan_observer/estimate']
    info = subprocess.run([ROSMOTOR, 'bag', 'info', bag], env=env, capture_output=True,
                          text=True, timeout=120)
    assert info.returncode == 1, info.stdout + info.stderr
    assert _lines(info.stderr) == ['rosmotor: bag %s: FAILED (the run stopped: %s); 50 '
                                   'complete ticks readable' % (bag, why)]


def _lines(text):
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.timeout(300)
def test_a_plugin_that_raises_leaves_a_failed_bag_with_its_ticks(plugin_env, tmp_path):
    bag = str(tmp_path / 'bag')
    r = subprocess.run([ROSMOTOR, 'reference', '--observer', 'boom_observer', '--duration',
                        '2', '--bag', bag, '--quiet'], env=plugin_env, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 1, r.stderr
    assert 'Traceback' not in r.stderr
    assert _lines(r.stderr) == [
        'rosmotor: reference: boom_observer failed at tick 500 (t = 0.5 s): RuntimeError: '
        'boom on the step to tick 500; bag %s closed marked failed, with the 500 tick(s) '
        'computed before' % bag]
    # Every tick computed before the failure, in a bag rosbags reads.
    raw = read_raw(bag)
    assert [t for t, _ in raw['/clock']] == [k * 1000000 for k in range(500)]
    assert len(raw['/boom_observer/estimate']) == 500
    assert len(raw['/controller/torque']) == 500
    reader = Reader(bag)
    reader.open()
    try:
        assert reader.message_count == sum(len(v) for v in raw.values())
    finally:
        reader.close()
    with open(os.path.join(bag, 'metadata.yaml'), encoding='utf-8') as f:
        custom = yaml.safe_load(f)['rosbag2_bagfile_information']['custom_data']
    why = 'boom_observer failed at tick 500 (t = 0.5 s): RuntimeError: boom on the step ' \
          'to tick 500'
    assert custom['rosmotor_failed'] == why
    assert yaml.safe_load(custom['rosmotor'])[FAILED] == why
    assert run_info(bag)[FAILED] == why
    # bag info and compare say so, each in one line.
    info = subprocess.run([ROSMOTOR, 'bag', 'info', bag], env=plugin_env,
                          capture_output=True, text=True, timeout=120)
    assert info.returncode == 1
    assert _lines(info.stderr) == ['rosmotor: bag %s: FAILED (the run stopped: %s); 500 '
                                   'complete ticks readable' % (bag, why)]
    state = [line for line in info.stdout.splitlines() if line.startswith('state:')]
    assert state == ['state:    FAILED (the run stopped: %s); closed with the 500 tick(s) '
                     'computed before (metadata.yaml and indexed MCAP)' % why]
    cmp = subprocess.run([ROSMOTOR, 'compare', bag, '--out', str(tmp_path / 'cmp'),
                          '--window', '0.1'], env=plugin_env, capture_output=True, text=True,
                         timeout=240)
    notes = [line for line in cmp.stdout.splitlines() if 'failed run' in line]
    assert notes == ['compare: bag %s is from a failed run (%s): it holds 500 of 2000 '
                     'planned ticks' % (bag, why)], cmp.stdout + cmp.stderr


def _tick(w, k):
    s = k * 1000000
    w.write('/clock', s, msgs.encode_clock(s))
    w.write('/plant/measurement', s, msgs.measurement(s, 0.1 * k))


@pytest.mark.timeout(60)
def test_the_writer_closes_a_bag_marked_failed_when_its_run_raises(tmp_path):
    bag = str(tmp_path / 'bag')
    cfg = config.load(None, [('sim_clock.duration', 1.0)])
    with pytest.raises(ZeroDivisionError):
        with BagWriter(bag, OBSERVERS, {'config': cfg, 'ticks': 1000}) as w:
            for k in range(7):
                _tick(w, k)
            1 / 0
    raw = read_raw(bag)
    assert len(raw['/clock']) == len(raw['/plant/measurement']) == 7
    assert run_info(bag)[FAILED] == 'ZeroDivisionError: division by zero'
    with open(os.path.join(bag, RUN_FILE), encoding='utf-8') as f:
        assert yaml.safe_load(f)[FAILED] == 'ZeroDivisionError: division by zero'
    assert failure_note(bag) == ('bag %s is from a failed run (ZeroDivisionError: division '
                                 'by zero): it holds 0 of 1000 planned ticks' % bag)
    # A run that ends well is not marked; close(failed=...) marks it by hand.
    good, marked = str(tmp_path / 'good'), str(tmp_path / 'marked')
    with BagWriter(good, OBSERVERS, {'config': cfg}) as w:
        _tick(w, 0)
    assert FAILED not in run_info(good) and failure_note(good) is None
    w = BagWriter(marked, OBSERVERS, {'config': cfg})
    _tick(w, 0)
    w.close(failed='stopped by hand')
    assert run_info(marked)[FAILED] == 'stopped by hand'
    assert read_raw(marked)['/clock'] == read_raw(good)['/clock']


@pytest.mark.timeout(60)
def test_bag_info_of_a_failed_bag_exits_non_zero(tmp_path, capsys):
    import io
    bag = str(tmp_path / 'bag')
    cfg = config.load(None, [('sim_clock.duration', 1.0)])
    w = BagWriter(bag, OBSERVERS, {'config': cfg})
    w.close(failed='a test')
    out, err = io.StringIO(), io.StringIO()
    assert bag_info(bag, stream=out, err=err) == 1
    assert 'FAILED (the run stopped: a test)' in err.getvalue()


@pytest.mark.timeout(300)
def test_the_report_marks_a_failed_run_in_its_rows_and_figure_titles(
        nan_env, nan_reference, tmp_path):
    failed, why = nan_reference
    env = dict(os.environ, **nan_env)
    good = str(tmp_path / 'good')
    r = subprocess.run([ROSMOTOR, 'reference', '--duration', '0.2', '--bag', good, '--quiet'],
                       env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    out = tmp_path / 'cmp'
    cmp = subprocess.run([ROSMOTOR, 'compare', failed, good, '--out', str(out), '--window',
                          '0.01'], env=env, capture_output=True, text=True, timeout=240)
    assert cmp.returncode == 0, cmp.stdout + cmp.stderr
    mark = 'FAILED at tick 50: %s' % why
    md = (out / 'report.md').read_text(encoding='utf-8')
    rows = [line for line in md.splitlines() if line.startswith(('| bag', '| good'))]
    assert len(rows) == 2, md
    assert rows[0].startswith('| bag (%s) |' % mark), rows[0]
    assert 'FAILED' not in rows[1]
    assert '**%s** (50 of 1000 planned ticks).' % mark in md
    # Each of the failed run's four figures and the four overlays that hold it.
    metrics = json.loads((out / 'metrics.json').read_text(encoding='utf-8'))
    assert [m['failed'] for m in metrics] == [mark, None]
    page = (out / 'report.html').read_text(encoding='utf-8')
    titles = re.findall(r'"text":"(F[1-4] [^"]*)","x":0.5', page)
    assert len(titles) == 12, titles
    marked = [t for t in titles if t.endswith('\\u003cbr\\u003e' + mark)
              or t.endswith('\\u003cbr\\u003ebag ' + mark)]
    assert len(marked) == 8 and all(' - good:' not in t for t in marked), titles
