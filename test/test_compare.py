"""rosmotor compare: metrics against an independent computation, figures, report, bad bags."""
import errno
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from graphutil import mounted_tmpfs
from rosmotor import config
from rosmotor.sim.reference import run_to_bag
from rosmotor.wire.bag import BagError, BagWriter, Run

PNG = b'\x89PNG\r\n\x1a\n'
# name: (duration, observer, noise, extra settings)
RUNS = {
    'ii-clean': (12.0, 'ii_observer', 0.0, []),
    'ii-noisy': (12.0, 'ii_observer', 3e-4, [('plant.seed', 5)]),
    'sm-clean': (4.0, 'sm_observer', 0.0, []),
    'sm-noisy': (12.0, 'sm_observer', 3e-4, []),
    'swap': (11.0, 'ii_observer', 3e-4, [('controller.swap_schedule', '10.5:sm_observer')]),
}


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """
    Small reference bags: both observers, noise and no noise, one with a swap.
    """
    root = tmp_path_factory.mktemp('bags')
    out = {}
    for name, (duration, obs, noise, extra) in RUNS.items():
        cfg = config.load(None, [('sim_clock.duration', duration),
                                 ('controller.active_observer', obs),
                                 ('plant.noise', noise)] + extra)
        out[name] = str(root / name)
        run_to_bag(cfg, out[name])
    return out


@pytest.fixture(scope='module')
def compared(bags, tmp_path_factory):
    """
    ``rosmotor compare`` on every bag, through the installed executable.
    """
    import sys
    exe = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    out = tmp_path_factory.mktemp('cmp') / 'out'
    p = subprocess.run([exe, 'compare'] + list(bags.values()) + ['--out', str(out)],
                       capture_output=True, text=True, timeout=280)
    assert p.returncode == 0, p.stderr
    with open(out / 'metrics.json', encoding='utf-8') as f:
        metrics = {os.path.basename(m['bag']): m for m in json.load(f)}
    return out, metrics, p.stdout


def _independent(path, t0=10.0):
    """
    The metrics straight from the decoded topics, with the formulas written out here.
    """
    run = Run(path)
    cfg = run.config
    st = run.series('/plant/state')
    t = st['t']
    x1, x2 = st['position'][:, 0], st['velocity'][:, 0]
    ref = run.series('/controller/reference')
    r, dr = ref['position'][:, 0], ref['velocity'][:, 0]
    tq = run.series('/controller/torque')
    u = tq['effort'][:, 0]
    active = np.array(tq['frame_id'])
    assert np.array_equal(st['stamp_ns'], ref['stamp_ns'])
    assert np.array_equal(st['stamp_ns'], tq['stamp_ns'])
    est = {o: (run.series('/%s/estimate' % o), run.series('/%s/parameters' % o))
           for o in ('ii_observer', 'sm_observer')}
    xh2 = np.select([active == o for o in est], [est[o][0]['velocity'][:, 0] for o in est])
    th1 = np.where(active == 'ii_observer', est['ii_observer'][1]['position'][:, 0],
                   est['sm_observer'][1]['position'][:, 0])
    th2 = np.where(active == 'ii_observer', est['ii_observer'][1]['position'][:, 1],
                   est['sm_observer'][1]['position'][:, 1])
    p, c = cfg['plant'], cfg['controller']
    # The paper's reference has r'' = 0 everywhere.
    ustar = (p['theta1'] * x2 + p['theta2'] * np.tanh(p['vartheta'] * x2)
             - c['alpha1'] * (x1 - r) - c['alpha2'] * (x2 - dr))
    if t[-1] < t0:
        t0 = 0.0
    w = t >= t0 - 1e-9
    rms = lambda v: float(np.sqrt(np.mean(v[w] ** 2)))  # noqa: E731
    seg = (t < 50.0)
    e = x1[seg] - 1.0
    band = 0.02 * (1.0 - x1[0])
    out_idx = np.nonzero(np.abs(e) > band)[0]
    settle = None if out_idx[-1] == seg.sum() - 1 else t[out_idx[-1] + 1]
    return {
        'rms_tracking_error': rms(r - x1),
        'rms_velocity_error': rms(x2 - xh2),
        'rms_torque_error': rms(u - ustar),
        'chattering': float(np.sum(np.abs(np.diff(u[w])))
                            / (t[w][-1] - t[w][0])),
        'theta_error_final': [th1[-1] - p['theta1'], th2[-1] - p['theta2']],
        'overshoot': max(0.0, float(e.max())) / (1.0 - x1[0]) * 100.0,
        'settling': settle,
        'window_start': t0,
    }


@pytest.mark.timeout(300)
def test_compare_writes_metrics_figures_and_report(bags, compared):
    """metrics.json has one entry per bag with the fields; >= 8 PNGs; report links them."""
    out, metrics, stdout = compared
    assert set(metrics) == set(RUNS)
    for name, (duration, obs, noise, _) in RUNS.items():
        m = metrics[name]
        for key in ('bag', 'observer', 'noise', 'rms_tracking_error', 'rms_velocity_error',
                    'rms_torque_error', 'theta_error_final', 'chattering', 'steps',
                    'window_start', 'observer_segments', 'per_observer', 'figures'):
            assert key in m, (name, key)
        assert m['noise'] == noise
        assert m['duration'] == pytest.approx(duration)
        assert len(m['theta_error_final']) == 2
        assert m['window_start'] == (10.0 if duration > 10.0 else 0.0)
        if name != 'swap':
            assert m['observer'] == obs
    assert metrics['swap']['observer'] == 'ii_observer->sm_observer'
    assert metrics['swap']['observer_segments'] == [[0.0, 'ii_observer'],
                                                    [10.5, 'sm_observer']]
    figs = sorted(os.listdir(out / 'figures'))
    # 5 runs x F1-F4, plus I&I vs SM overlays at noise 0 and 3e-4.
    assert len(figs) == 5 * 4 + 2 * 4
    for f in figs:
        with open(out / 'figures' / f, 'rb') as fh:
            assert fh.read(8) == PNG, f
    report = (out / 'report.md').read_text()
    assert '## Metrics' in report and '## I&I vs SM' in report
    for f in figs:
        assert '(figures/%s)' % f in report
    for name in RUNS:
        assert '| %s |' % name in report


@pytest.mark.timeout(300)
@pytest.mark.parametrize('name', sorted(RUNS))
def test_metrics_agree_with_an_independent_computation(bags, compared, name):
    """Every metric is within 1 % of a computation from the raw topics."""
    _, metrics, _ = compared
    m = metrics[name]
    ind = _independent(bags[name])
    assert m['window_start'] == ind['window_start']
    for key in ('rms_tracking_error', 'rms_velocity_error', 'rms_torque_error', 'chattering'):
        assert m[key] == pytest.approx(ind[key], rel=0.01), key
    for a, b in zip(m['theta_error_final'], ind['theta_error_final']):
        assert a == pytest.approx(b, rel=0.01, abs=1e-12)
    step = m['steps'][0]
    assert step['t_step'] == 0.0 and step['to'] == 1.0
    assert step['overshoot_pct'] == pytest.approx(ind['overshoot'], rel=0.01, abs=1e-9)
    if ind['settling'] is None:
        assert step['settling_time'] is None
    else:
        assert step['settling_time'] == pytest.approx(ind['settling'], rel=0.01)


@pytest.mark.timeout(120)
def test_i_and_i_settles_and_sm_is_worse(compared):
    """Sanity of the numbers themselves on these short runs."""
    _, m, _ = compared
    assert m['ii-clean']['steps'][0]['settling_time'] == pytest.approx(9.1, abs=0.2)
    assert m['ii-clean']['rms_velocity_error'] < 1e-5
    assert m['sm-noisy']['rms_tracking_error'] > 10 * m['ii-noisy']['rms_tracking_error']


def _foreign_bag(path):
    """
    A valid rosbag2/MCAP bag that is not a rosmotor run.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    String = ts.types['std_msgs/msg/String']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection('/chatter', String.__msgtype__, typestore=ts)
        w.write(c, 1, ts.serialize_cdr(String('hello'), String.__msgtype__))


@pytest.fixture(scope='module')
def bad_bags(bags, tmp_path_factory):
    """
    Bags compare must refuse: foreign, empty, truncated, missing, a plain file, no data.
    """
    root = tmp_path_factory.mktemp('bad')
    out = {}
    out['foreign'] = str(root / 'foreign')
    _foreign_bag(out['foreign'])
    out['empty-dir'] = str(root / 'empty-dir')
    os.makedirs(out['empty-dir'])
    out['missing'] = str(root / 'missing')
    out['plain-file'] = str(root / 'notes.txt')
    with open(out['plain-file'], 'w') as f:
        f.write('not a bag\n')
    # A rosmotor bag whose MCAP file was cut in the middle.
    trunc = str(root / 'truncated')
    shutil.copytree(bags['sm-clean'], trunc)
    mcap = [f for f in os.listdir(trunc) if f.endswith('.mcap')][0]
    size = os.path.getsize(os.path.join(trunc, mcap))
    with open(os.path.join(trunc, mcap), 'r+b') as f:
        f.truncate(size // 2)
    out['truncated'] = trunc
    # A recorder killed before closing: no metadata.yaml, only the run description.
    killed = str(root / 'killed')
    shutil.copytree(bags['sm-clean'], killed)
    os.remove(os.path.join(killed, 'metadata.yaml'))
    out['killed'] = killed
    # A rosmotor bag with no messages at all.
    cfg = config.load(None, [('sim_clock.duration', 1.0)])
    empty = str(root / 'no-messages')
    BagWriter(empty, cfg['controller']['observers'],
              {'source': 'reference', 'observer': 'ii_observer', 'config': cfg}).close()
    out['no-messages'] = empty
    return out


BAD = ('foreign', 'empty-dir', 'missing', 'plain-file', 'truncated', 'killed', 'no-messages')


@pytest.mark.timeout(120)
@pytest.mark.parametrize('kind', BAD)
def test_bad_bags_give_one_line_and_non_zero_exit(bags, bad_bags, kind, rosmotor_bin,
                                                  tmp_path):
    """Each unusable bag is named in a one-line error; no traceback, no partial output."""
    path = bad_bags[kind]
    out = tmp_path / 'out'
    p = subprocess.run([rosmotor_bin, 'compare', path, bags['sm-clean'], '--out', str(out)],
                       capture_output=True, text=True, timeout=110)
    assert p.returncode != 0
    assert 'Traceback' not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert path in lines[0]
    assert not (out / 'metrics.json').exists()


@pytest.mark.timeout(60)
@pytest.mark.parametrize('kind', BAD)
def test_bad_bags_raise_bag_error(bad_bags, kind):
    """In-process, the same bags raise BagError naming the path."""
    from rosmotor.analysis.metrics import RunData
    with pytest.raises(BagError) as e:
        RunData(bad_bags[kind])
    assert bad_bags[kind] in str(e.value)


@pytest.mark.timeout(300)
def test_paper_report_with_reference_bags(tmp_path, rosmotor_bin):
    """
    The paper report records the six runs with the reference loop and checks the claims.

    Its runs are shorter than the paper's, so no claim is judged on them.
    """
    out = tmp_path / 'paper'
    r = subprocess.run([rosmotor_bin, 'paper-report', '--reference', '--duration', '3',
                        '--seeds', '2', '--extras-duration', '3', '--quiet', '--out', str(out)],
                       capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stderr
    assert str(out / 'report.md') in r.stdout, r.stdout
    text = (out / 'report.md').read_text()
    assert "## The paper's claims (section 3.4)" in text
    claims_part = text.split("## The paper's claims")[1].split('\n## ')[0]
    assert '| holds |' not in claims_part and '**differs**' not in claims_part
    assert claims_part.count('| not judged |') == 18
    assert 'No claim is judged on these runs. 18 not judged' in claims_part
    assert '## Beyond the paper' in text and '## I&I vs SM vs EKF' in text
    assert '## The EKF against I&I and SM' in text
    assert sorted(os.listdir(out / 'bags')) == [
        'ekf_observer-noise0', 'ekf_observer-noise0.0003', 'ii_observer-noise0',
        'ii_observer-noise0.0003', 'sm_observer-noise0', 'sm_observer-noise0.0003']
    figs = os.listdir(out / 'figures')
    assert len([f for f in figs if f.startswith('mc-')]) == 8
    assert len(figs) == 6 * 4 + 2 * 4 + 8
    for f in figs:
        assert '(figures/%s)' % f in text
    beyond = json.loads((out / 'beyond.json').read_text())
    assert [r['runs'] for r in beyond['rows']] == [1, 2] * 6
    metrics = json.loads((out / 'metrics.json').read_text())
    assert len(metrics) == 6


@pytest.mark.timeout(120)
def test_paper_report_command_needs_bags_or_reference(rosmotor_bin, tmp_path):
    """The paper-report command without bags and without --reference explains itself."""
    p = subprocess.run([rosmotor_bin, 'paper-report', '--out', str(tmp_path / 'o')],
                       capture_output=True, text=True, timeout=100)
    assert p.returncode != 0 and 'Traceback' not in p.stderr
    assert '--reference' in p.stderr


@pytest.mark.timeout(120)
def test_fast_decoding_equals_the_bag_reader(bags):
    """The vectorised JointState decoding gives exactly what rosmotor.wire.bag.Run decodes."""
    from rosmotor.wire import msgs
    run = Run(bags['swap'])
    for topic in run.raw:
        if topic in ('/clock', '/controller/active_observer'):
            continue
        fast, slow = msgs.decode_joint_states(run.raw[topic]), run.series(topic)
        assert fast is not None, topic
        for key in ('t', 'stamp_ns', 'position', 'velocity', 'effort'):
            np.testing.assert_array_equal(fast[key], slow[key], err_msg=topic)
        assert fast['frame_id'] == slow['frame_id']
    # Messages of one size but another layout are left to the bag reader.
    odd = bytearray(msgs.torque(1, 2.0, 'ii_observer'))
    odd[-9] = 1                                   # a padding byte, not zero
    mixed = [(0, msgs.torque(0, 1.0, 'ii_observer')), (1, bytes(odd))]
    assert msgs.decode_joint_states(mixed) is None


def _compare(rosmotor_bin, args, timeout=110):
    p = subprocess.run([rosmotor_bin, 'compare'] + args, capture_output=True, text=True,
                       timeout=timeout)
    return p


def _one_line_refusal(p, *words):
    assert p.returncode != 0
    assert 'Traceback' not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    for w in words:
        assert w in lines[0], p.stderr


@pytest.fixture(scope='module')
def short_bags(tmp_path_factory):
    """
    Two 1 s reference bags (I&I and SM), quick to compare.
    """
    root = tmp_path_factory.mktemp('short')
    out = {}
    for obs in ('ii_observer', 'sm_observer'):
        out[obs] = str(root / obs)
        run_to_bag(config.load(None, [('sim_clock.duration', 1.0),
                                      ('controller.active_observer', obs)]), out[obs])
    return out


@pytest.mark.timeout(120)
def test_out_naming_a_file_is_refused(short_bags, rosmotor_bin, tmp_path):
    """--out naming an existing file (or below one) is one line; the file stays as it was."""
    target = tmp_path / 'notes.txt'
    target.write_text('mine\n')
    p = _compare(rosmotor_bin, [short_bags['ii_observer'], '--out', str(target)])
    _one_line_refusal(p, str(target), 'is a file')
    assert target.read_text() == 'mine\n'
    below = target / 'report'
    p = _compare(rosmotor_bin, [short_bags['ii_observer'], '--out', str(below)])
    _one_line_refusal(p, str(below), 'cannot be created')


@pytest.mark.timeout(120)
@pytest.mark.parametrize('window', ['nan', '-5', 'inf'])
def test_bad_window_is_refused(short_bags, rosmotor_bin, tmp_path, window):
    """--window must be a finite number >= 0: one line, nothing written."""
    out = tmp_path / 'out'
    p = _compare(rosmotor_bin, [short_bags['ii_observer'], '--out', str(out),
                                '--window', window])
    _one_line_refusal(p, '--window', 'finite number >= 0')
    assert not out.exists()


@pytest.mark.timeout(200)
def test_rerun_into_a_report_directory_replaces_only_what_compare_wrote(short_bags, tmp_path):
    """A second compare into the same --out clears the first one's files, and no others."""
    from rosmotor.analysis.report import compare, MANIFEST
    from rosmotor.errors import RosmotorError as UsageError
    out = tmp_path / 'out'
    first = compare([short_bags['ii_observer'], short_bags['sm_observer']], str(out))
    assert len(first['figures']) == 2 * 4 + 4
    (out / 'notes.txt').write_text('mine\n')
    (out / 'figures' / 'mine.png').write_bytes(PNG)
    second = compare([short_bags['sm_observer']], str(out))
    figs = sorted(os.listdir(out / 'figures'))
    assert figs == sorted([os.path.basename(p) for p in second['figures']] + ['mine.png'])
    assert (out / 'notes.txt').read_text() == 'mine\n'
    assert len(json.loads((out / 'metrics.json').read_text())) == 1
    listed = (out / MANIFEST).read_text().split()
    assert 'notes.txt' not in listed and 'figures/mine.png' not in listed
    assert 'metrics.json' in listed and 'report.md' in listed
    # A report that compare did not list as its own is not touched.
    other = tmp_path / 'other'
    os.makedirs(other)
    (other / 'report.md').write_text('my report\n')
    with pytest.raises(UsageError, match='choose a new directory'):
        compare([short_bags['sm_observer']], str(other))
    assert (other / 'report.md').read_text() == 'my report\n'
    assert sorted(os.listdir(other)) == ['report.md']


def _reestimation_bag(source, observer, out):
    """
    The bag `rosmotor replay SOURCE --observer OBSERVER --bag OUT` writes with the recorded
    gains: the source's own estimates of that observer are what the fresh one reproduces
    (test_bags.py checks this bit for bit through the graph).
    """
    from rosmotor.wire import msgs
    from rosmotor.wire.bag import read_raw, run_info
    run = run_info(source)
    raw = read_raw(source)
    info = {'source': 'replay', 'observer': observer, 'ticks': run['ticks'],
            'replay_of': os.path.abspath(source), 'params': [], 'config': run['config']}
    keep = [t.name for t in msgs.topics([observer])]
    rows = sorted((t, keep.index(topic), topic, d) for topic in keep
                  for t, d in raw.get(topic, []))
    with BagWriter(out, [observer], info) as w:
        for t, _, topic, data in rows:
            w.write(topic, t, data)
    return out


@pytest.mark.timeout(200)
def test_reestimation_bag_is_compared_open_loop(bags, tmp_path):
    """SM re-estimated on an I&I run: SM's errors against the truth, I&I's loop labelled."""
    from rosmotor.analysis.report import compare
    src = bags['ii-noisy']
    re_sm = _reestimation_bag(src, 'sm_observer', str(tmp_path / 're-sm'))
    out = tmp_path / 'out'
    res = compare([src, re_sm], str(out))
    orig, re = res['metrics']
    assert re['open_loop'] and not orig['open_loop']
    assert re['observer'] == 'sm_observer' and re['loop_observer'] == 'ii_observer'
    assert re['replay_of'] == os.path.abspath(src)
    # The open-loop metrics are SM's on this data; the loop's are the recorded run's.
    assert re['rms_velocity_error'] == orig['per_observer']['sm_observer']['rms_velocity_error']
    assert re['theta_error_final'] == orig['per_observer']['sm_observer']['theta_error_final']
    assert re['rms_velocity_error'] != orig['rms_velocity_error']
    for key in ('rms_tracking_error', 'rms_torque_error', 'chattering'):
        assert re[key] == orig[key], key
    ind = _independent(src)
    run = Run(re_sm)
    xh2 = run.series('/sm_observer/estimate')['velocity'][:, 0]
    x2 = run.series('/plant/state')['velocity'][:, 0]
    t = run.series('/plant/state')['t']
    w = t >= 10.0
    np.testing.assert_allclose(re['rms_velocity_error'],
                               np.sqrt(np.mean((x2 - xh2)[w] ** 2)), rtol=1e-12)
    assert ind['rms_tracking_error'] == pytest.approx(re['rms_tracking_error'], rel=1e-12)
    text = (out / 'report.md').read_text()
    assert '## Open-loop re-estimations' in text
    assert 'SM, re-estimated open loop (loop: I&I)' in text
    assert 'SM re-estimated on the I&I loop of `%s`' % os.path.abspath(src) in text
    row = [line for line in text.splitlines() if line.startswith('| re-sm |')][0]
    assert row.count('(loop)') == 4     # tracking, torque, TV(u), the step at 0 s
    # Not a closed-loop SM run: no I&I vs SM overlay from it.
    assert not [f for f in os.listdir(out / 'figures') if f.startswith('overlay')]


@pytest.mark.graph
@pytest.mark.timeout(240)
def test_compare_reads_a_real_replay_bag(tmp_path, ros_env, rosmotor_bin):
    """`replay --observer sm_observer` of an I&I run compares as an open-loop re-estimation."""
    src = str(tmp_path / 'ii')
    run_to_bag(config.load(None, [('sim_clock.duration', 0.5)]), src)
    re_sm = str(tmp_path / 're-sm')
    p = subprocess.run([rosmotor_bin, 'replay', src, '--observer', 'sm_observer', '--bag',
                        re_sm, '--quiet'], env=ros_env, capture_output=True, text=True,
                       timeout=200)
    assert p.returncode == 0, p.stderr
    out = tmp_path / 'out'
    p = _compare(rosmotor_bin, [src, re_sm, '--out', str(out)])
    assert p.returncode == 0, p.stderr
    orig, re = json.loads((out / 'metrics.json').read_text())
    assert re['open_loop'] and re['loop_observer'] == 'ii_observer'
    assert re['rms_velocity_error'] == orig['per_observer']['sm_observer']['rms_velocity_error']
    assert re['rms_tracking_error'] == orig['rms_tracking_error']


def _files(out):
    return sorted(os.path.relpath(os.path.join(d, n), out)
                  for d, _, names in os.walk(out) for n in names)


@pytest.mark.timeout(200)
def test_a_write_failing_part_way_is_one_line_and_the_next_compare_cleans_up(
        short_bags, tmp_path, monkeypatch, capsys):
    """ENOSPC while report.html is written: exit 4, one line; a rerun keeps only its own."""
    from rosmotor.analysis import html
    from rosmotor.analysis.report import MANIFEST, PENDING
    from rosmotor.cli import main as cli
    out = tmp_path / 'out'
    bags = [short_bags['ii_observer'], short_bags['sm_observer']]
    assert cli.main(['compare', bags[0], '--out', str(out)]) == 0
    (out / 'notes.txt').write_text('mine\n')
    (out / 'figures' / 'mine.png').write_bytes(PNG)
    real = html.write_report

    def full(text, out_dir, interactive, path, title):
        with open(path, 'w') as f:
            f.write(text[:100])  # a partial file, as a full disk leaves it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
    monkeypatch.setattr(html, 'write_report', full)
    capsys.readouterr()
    assert cli.main(['compare'] + bags + ['--out', str(out)]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert 'report.html' in err[0] and 'No space left on device' in err[0]
    assert 'removes what this one left' in err[0]
    left = _files(out)
    assert PENDING in left and MANIFEST not in left
    assert len([f for f in left if f.endswith('.png')]) == 2 * 4 + 4 + 1
    # Space freed: the same --out is taken, and only what the failed run wrote goes.
    monkeypatch.setattr(html, 'write_report', real)
    res = cli.main(['compare', bags[1], '--out', str(out)])
    capsys.readouterr()
    assert res == 0
    want = sorted(['notes.txt', 'figures/mine.png', 'metrics.json', 'report.md',
                   'report.html', MANIFEST] + ['figures/01-sm_observer_F%d.png' % i
                                               for i in range(1, 5)])
    assert _files(out) == want
    assert (out / 'notes.txt').read_text() == 'mine\n'
    assert (out / 'report.html').read_text().startswith('<!DOCTYPE html>')


@pytest.fixture
def small_disk(tmp_path):
    """
    A real 1 MB tmpfs (root only; skipped otherwise), unmounted afterwards.
    """
    yield from mounted_tmpfs(tmp_path / 'small', '1m')


@pytest.mark.timeout(300)
def test_compare_on_a_real_full_tmpfs(short_bags, small_disk, rosmotor_bin):
    """A 1 MB tmpfs fills during compare: one line, exit 4; after freeing space a rerun works."""
    from rosmotor.analysis.report import MANIFEST, PENDING
    out = small_disk / 'out'
    bags = [short_bags['ii_observer'], short_bags['sm_observer']]
    p = _compare(rosmotor_bin, bags + ['--out', str(out)], timeout=280)
    _one_line_refusal(p, str(out), 'No space left on device')
    assert p.returncode == 4
    assert PENDING in _files(out)
    # Full from the start: the same line, and nothing but an empty figures/ is added.
    filler = small_disk / 'filler'
    with open(filler, 'wb') as f:
        try:
            while True:
                f.write(b'\0' * 65536)
                f.flush()
        except OSError:
            pass
    other = small_disk / 'other'
    p = _compare(rosmotor_bin, bags + ['--out', str(other)], timeout=280)
    _one_line_refusal(p, str(other), 'No space left on device')
    assert p.returncode == 4
    os.remove(filler)
    subprocess.run(['mount', '-o', 'remount,size=64m', str(small_disk)], check=True,
                   capture_output=True, timeout=20)
    for d in (out, other):
        p = _compare(rosmotor_bin, bags + ['--out', str(d)], timeout=280)
        assert p.returncode == 0, p.stderr
        files = _files(d)
        assert PENDING not in files and MANIFEST in files
        assert (d / MANIFEST).read_text().split() == [f for f in files if f != MANIFEST]
        assert len([f for f in files if f.endswith('.png')]) == 2 * 4 + 4


@pytest.mark.timeout(30)
@pytest.mark.parametrize('start', [0.0, 0.0105, 0.05, 0.2])
def test_the_error_window_selects_the_ticks_a_mask_selects(start):
    """A slice where the window is the run's last ticks, else the mask itself."""
    from rosmotor.analysis.metrics import _window
    t = np.arange(100) * 1e-3
    mask = t >= start - 1e-9
    for times in (t, t[::-1].copy(), np.r_[t[50:], t[:50]]):
        v = np.arange(len(times), dtype=float) * 0.5
        w, count = _window(times, start)
        want = times >= start - 1e-9
        assert count == int(want.sum()) == int(mask.sum())
        assert np.array_equal(v[w], v[want])
        assert isinstance(w, slice) == (times is t or count in (0, len(t)))


@pytest.mark.timeout(60)
def test_band_percentiles_are_numpys_nanpercentile():
    """The Monte-Carlo bands' percentiles equal np.nanpercentile, NaN seeds and inf included."""
    import warnings
    from rosmotor.analysis.figures import band_percentiles
    rng = np.random.default_rng(7)
    q = (0, 10, 50, 90, 100)
    v = rng.normal(size=(3000, 5))
    assert np.array_equal(band_percentiles(v, q), np.percentile(v, q, axis=1))
    v[1000:, 2] = np.nan                     # a seed that diverged
    v[200:210, :] = np.nan                   # no seed left
    v[400:500, 3] = np.inf
    v[rng.integers(0, 3000, 40), rng.integers(0, 5, 40)] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        expected = np.nanpercentile(v, q, axis=1)
        got = band_percentiles(v, q)
    assert got.shape == (5, 3000) and np.isnan(got[:, 200:210]).all()
    assert np.array_equal(got, expected, equal_nan=True)
