"""The batch (one compiled trace per run) against the scalar loop, divergence, rosmotor sweep."""
import errno
import json
import os
import subprocess

import numpy as np
import pytest

from graphutil import mounted_tmpfs, scalar_rows as _scalar
from rosmotor import config
from rosmotor.analysis import metrics, sweep
from rosmotor.core.loop import DivergenceError
from rosmotor.sim import batch as batch_mod
from rosmotor.sim.reference import simulate


def _cfg(duration, *over):
    return config.load(None, [('sim_clock.duration', duration)] + list(over))


def simulate_batch(cfgs, **kw):
    [res] = sweep.simulate_batch(cfgs, **kw)
    return res


SIGNALS = ('y', 'x1', 'x2', 'u', 'r', 'xh1', 'xh2', 'th1', 'th2')


def _same_as_scalar(res, cfgs):
    for i, cfg in enumerate(cfgs):
        ref = _scalar(cfg)
        assert len(ref) == res.series['x1'].shape[0]
        for j, name in enumerate(SIGNALS):
            assert np.array_equal(res.series[name][:, i], ref[:, j]), (i, name)


@pytest.mark.timeout(120)
def test_batch_equals_scalar_reference_loop():
    """Runs that differ in gain, seed, observer and reference give the scalar loop's floats."""
    cfgs = [
        _cfg(2.0, ('plant.noise', 3e-4), ('plant.seed', 3)),
        _cfg(2.0, ('plant.noise', 3e-4), ('plant.seed', 4), ('ii_observer.k1', 20.0)),
        _cfg(2.0, ('controller.active_observer', 'sm_observer'), ('plant.noise', 3e-4),
             ('plant.seed', 3), ('sm_observer.c1', 0.8)),
        _cfg(2.0, ('controller.reference', 'sines'), ('controller.alpha1', 1.0)),
        _cfg(2.0, ('controller.active_observer', 'sm_observer'),
             ('controller.reference', 'constant'), ('controller.reference_value', 0.7),
             ('plant.theta1', 0.3)),
    ]
    res = simulate_batch(cfgs, record=SIGNALS, record_every=1)
    assert res.runs == 5 and not res.diverged.any()
    assert res.series['x1'].shape == (2000, 5)
    _same_as_scalar(res, cfgs)


@pytest.mark.timeout(120)
def test_batch_equals_scalar_with_estimate_sign_and_swaps():
    """The SM sign from its own estimate and a scheduled swap follow the scalar loop too."""
    cfgs = [
        _cfg(1.5, ('sm_observer.velocity_sign_source', 'estimate'),
             ('controller.swap_schedule', '0.5:sm_observer, 1.0:ii_observer'),
             ('plant.noise', 3e-4), ('plant.seed', s)) for s in (0, 1)]
    _same_as_scalar(simulate_batch(cfgs, record=SIGNALS, record_every=1), cfgs)


@pytest.mark.timeout(120)
def test_batch_metrics_match_the_series():
    """The metrics of a run equal those computed from its recorded series."""
    cfgs = [_cfg(3.0, ('plant.noise', 3e-4), ('plant.seed', s)) for s in (0, 1)]
    res = simulate_batch(cfgs, record=('x1', 'x2', 'r', 'u', 'u_star', 'xh2', 'th1'),
                         record_every=1, window_start=1.0)
    s = res.series
    w = res.t >= 1.0 - 1e-9
    for i in range(2):
        rms = lambda v: np.sqrt(np.mean(v[w, i] ** 2))  # noqa: E731
        assert res.metrics['rms_tracking_error'][i] == pytest.approx(rms(s['r'] - s['x1']))
        assert res.metrics['rms_velocity_error'][i] == pytest.approx(rms(s['x2'] - s['xh2']))
        assert res.metrics['rms_torque_error'][i] == pytest.approx(rms(s['u'] - s['u_star']))
        tv = np.abs(np.diff(s['u'][w, i])).sum() / (2.0 - 0.001)
        assert res.metrics['chattering'][i] == pytest.approx(tv)
        assert res.metrics['theta1_error_final'][i] == pytest.approx(s['th1'][-1, i] - 0.4)


@pytest.mark.timeout(120)
def test_batch_metrics_are_the_comparison_metrics_of_the_runs_bag(tmp_path):
    """
    One place for the metrics: a batch run's are `compare`'s of its bag, to the last bit.
    """
    from rosmotor.sim.reference import run_to_bag
    cfgs = [_cfg(2.0, ('plant.noise', 3e-4), ('plant.seed', 5),
                 ('controller.swap_schedule', '1.2:sm_observer')),
            _cfg(2.0, ('controller.active_observer', 'sm_observer'),
                 ('controller.reference', 'sines'))]
    res = simulate_batch(cfgs, window_start=0.5)
    for i, cfg in enumerate(cfgs):
        bag = str(tmp_path / ('b%d' % i))
        run_to_bag(cfg, bag)
        m = metrics.run_metrics(metrics.RunData(bag), window_start=0.5)
        for key in ('rms_tracking_error', 'rms_velocity_error', 'rms_torque_error',
                    'chattering', 'max_velocity_error'):
            assert res.metrics[key][i] == m[key], key
        assert [res.metrics['theta%d_error_final' % j][i] for j in (1, 2)] == \
            m['theta_error_final']
        for o, per in m['per_observer'].items():
            assert res.metrics['rms_velocity_error.%s' % o][i] == per['rms_velocity_error']


@pytest.mark.timeout(120)
def test_divergence_is_detected_per_run_without_poisoning_the_others():
    """A run that blows up is dropped with its time and variable; the others are unchanged."""
    good = [_cfg(1.0, ('plant.noise', 3e-4), ('plant.seed', 1)),
            _cfg(1.0, ('plant.noise', 3e-4), ('plant.seed', 2), ('ii_observer.k1', 10.0))]
    bad = _cfg(1.0, ('plant.noise', 3e-4), ('plant.seed', 1), ('ii_observer.k1', 3000.0))
    mixed = simulate_batch([good[0], bad, good[1]], record=('x1', 'u'), record_every=1)
    alone = simulate_batch(good, record=('x1', 'u'), record_every=1)
    assert list(mixed.diverged) == [False, True, False]
    assert 0.0 <= mixed.diverge_time[1] < 0.1
    assert mixed.diverge_variable[1]
    assert np.isnan(mixed.metrics['rms_velocity_error'][1])
    # From the divergence on the run is masked, not carried along as inf/NaN.
    k = int(round(mixed.diverge_time[1] / 0.001))
    assert np.isnan(mixed.series['x1'][k:, 1]).all()
    assert np.isfinite(mixed.series['x1'][:k, 1]).all()
    for name in ('x1', 'u'):
        np.testing.assert_array_equal(mixed.series[name][:, [0, 2]], alone.series[name])
    for key, v in alone.metrics.items():
        np.testing.assert_array_equal(mixed.metrics[key][[0, 2]], v, err_msg=key)
    # The scalar loop stops on the same run, at or after the batch's (stricter) threshold.
    with pytest.raises(DivergenceError) as e:
        simulate(bad, lambda k, v: None)
    assert e.value.tick >= k


@pytest.mark.timeout(60)
def test_non_finite_state_counts_as_divergence():
    """A NaN initial state is caught at tick 0 and named."""
    cfgs = [_cfg(0.05), _cfg(0.05)]
    cfgs[1]['plant']['x2_0'] = float('nan')
    res = simulate_batch(cfgs)
    assert list(res.diverged) == [False, True]
    assert res.diverge_time[1] == 0.0
    assert 'x2' in res.diverge_variable[1]
    assert np.isfinite(res.metrics['rms_tracking_error'][0])


@pytest.mark.timeout(60)
def test_runs_of_different_dt_share_a_batch():
    """Every run is its own trace: runs that differ in dt or duration run in one batch."""
    a, b = _cfg(0.02), _cfg(0.03, ('sim_clock.dt', 0.002))
    rows, stats = sweep.run_configs([a, b])
    assert stats['runs'] == 2 and stats['simulated_seconds'] == pytest.approx(0.05)
    assert rows == [sweep.run_configs([c])[0][0] for c in (a, b)]
    assert not any(r['diverged'] for r in rows)
    with pytest.raises(sweep.SweepError, match='share dt and duration'):
        sweep.simulate_batch([a, b], record=('x1',))


@pytest.mark.timeout(60)
def test_parallel_batches_equal_one_batch():
    """Splitting a batch over two processes changes nothing."""
    cfgs = [_cfg(0.5, ('plant.noise', 3e-4), ('plant.seed', s)) for s in range(5)]
    one, _ = sweep.run_configs(cfgs, jobs=1)
    two, stats = sweep.run_configs(cfgs, jobs=2)
    assert stats['jobs'] == 2
    assert one == two
    assert [len(p) for p in batch_mod.pieces(5, 16)] == [1] * 5
    assert [list(p) for p in batch_mod.pieces(5, 2)] == [[0, 1], [2, 3, 4]]


@pytest.mark.timeout(300)
def test_a_large_batch_gives_the_scalar_loops_floats():
    """
    1024 runs (where the batch used to be vectorised, about 1e-5 off for SM) give
    the floats of a batch of one, run for run.
    """
    over = [('controller.active_observer', 'sm_observer'), ('plant.noise', 3e-4)]
    cfgs = [_cfg(0.05, *over, ('plant.seed', s % 4)) for s in range(1024)]
    rows, _ = sweep.run_configs(cfgs, jobs=2)
    for s in range(4):
        alone, _ = sweep.run_configs([cfgs[s]])
        assert all(r == alone[0] for r in rows[s::4]), s
    res = simulate_batch(cfgs[:4], record=SIGNALS)
    _same_as_scalar(res, cfgs[:4])


@pytest.mark.timeout(30)
def test_parse_values():
    """Comma lists and LO:HI:N ranges."""
    assert sweep.parse_values('1,2.5,1e2') == [1.0, 2.5, 100.0]
    assert sweep.parse_values('0:10:3,88') == [0.0, 5.0, 10.0, 88.0]
    for bad in ('', 'x', '1:2', '1:2:0', 'nan'):
        with pytest.raises(sweep.SweepError):
            sweep.parse_values(bad)


@pytest.mark.timeout(30)
def test_window_verdict():
    """The window verdict: clean up to the claim, diverging right above it."""
    rows = [{'value': v, 'diverged': d} for v, d in ((1, 0), (88, 0), (100, 2), (200, 4))]
    w = sweep.window(rows, 88.0)
    assert w['reproduces'] is True
    assert (w['stable_up_to'], w['first_diverged'], w['claimed']) == (88, 100, 88.0)
    assert w['edge'] == [88, 100]
    rows[2]['diverged'] = 0
    assert sweep.window(rows, 88.0)['reproduces'] is False
    assert sweep.window(rows, 88.0)['stable_up_to'] == 100
    rows[1]['diverged'] = 1
    assert sweep.window(rows, 88.0)['reproduces'] is False


@pytest.mark.timeout(30)
@pytest.mark.parametrize('grid', [((1, 0), (5000, 1)), ((1, 0), (50, 0)),
                                  ((1, 0), (88, 0), (500, 1)), ((50, 0), (100, 1))])
def test_window_verdict_needs_a_grid_that_resolves_the_edge(grid):
    """A grid too coarse near the claim draws no conclusion and says what it cannot tell."""
    rows = [{'value': v, 'diverged': d} for v, d in grid]
    w = sweep.window(rows, 88.0)
    assert w['reproduces'] is None
    assert 'cannot tell' in w['verdict'] and '88' in w['verdict']
    assert sweep.verdict_text(w) == 'cannot be judged on this grid'


@pytest.mark.timeout(180)
def test_sweep_command(tmp_path, rosmotor_bin):
    """The sweep command writes the table, the page and the figure; divergence shows."""
    out = tmp_path / 'sw'
    p = subprocess.run([rosmotor_bin, 'sweep', '--param', 'ii_observer.k1', '--values',
                        '1,50,3000', '--noise', '3e-4', '--seeds', '2', '--duration', '0.5',
                        '--out', str(out), '--quiet', '--jobs', '1'],
                       capture_output=True, text=True, timeout=170)
    assert p.returncode == 0, p.stderr
    for name in ('sweep.json', 'sweep.md', 'sweep.png'):
        assert (out / name).stat().st_size > 0
    with open(out / 'sweep.png', 'rb') as f:
        assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    res = json.loads((out / 'sweep.json').read_text())
    assert res['param'] == 'ii_observer.k1'
    assert res['setup']['seeds'] == [0, 1]
    assert res['setup']['observers'] == ['ii_observer']
    assert [r['value'] for r in res['table']] == [1.0, 50.0, 3000.0]
    assert [r['diverged'] for r in res['table']] == [0, 0, 2]
    assert res['window']['first_diverged'] == 3000.0
    assert len(res['runs']) == 6
    md = (out / 'sweep.md').read_text()
    assert 'First divergence on this grid at ii_observer.k1 = 3000' in md
    assert 'somewhere in (50, 3000]' in md


@pytest.mark.timeout(120)
def test_sweep_two_point_grid_draws_no_window_conclusion(tmp_path, rosmotor_bin):
    """`--values 1,5000` cannot say whether the paper's window (0, 88] reproduces."""
    out = tmp_path / 'sw'
    p = subprocess.run([rosmotor_bin, 'sweep', '--param', 'ii_observer.k1', '--values',
                        '1,5000', '--duration', '0.5', '--out', str(out), '--quiet',
                        '--jobs', '1'], capture_output=True, text=True, timeout=110)
    assert p.returncode == 0, p.stderr
    assert 'paper window (0, 88] reproduces' not in p.stdout
    assert 'cannot be judged on this grid' in p.stdout, p.stdout
    assert 'somewhere in (1, 5000]' in p.stdout
    res = json.loads((out / 'sweep.json').read_text())
    assert res['window']['reproduces'] is None
    assert 'cannot be judged' in (out / 'sweep.md').read_text()


@pytest.mark.timeout(60)
@pytest.mark.parametrize('argv, words', [
    (['--param', 'ii_observer.nope', '--values', '1'], 'unknown parameter'),
    (['--param', 'controller.reference', '--values', '1'], 'numeric'),
    (['--param', 'ii_observer.k1', '--values', '1,x'], '--values'),
    (['--param', 'ii_observer.k1', '--values', '-1'], 'k1'),
])
def test_sweep_bad_requests(tmp_path, rosmotor_bin, argv, words):
    """A bad request is one line naming the problem, exit non-zero, no traceback."""
    p = subprocess.run([rosmotor_bin, 'sweep'] + argv + ['--out', str(tmp_path / 'o'),
                                                         '--quiet'],
                       capture_output=True, text=True, timeout=50)
    assert p.returncode != 0
    assert 'Traceback' not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], p.stderr
    assert not os.path.exists(tmp_path / 'o' / 'sweep.json')


@pytest.mark.timeout(30)
@pytest.mark.parametrize('text', ['1,,2', '1,2,', ',1'])
def test_parse_values_refuses_empty_items(text):
    """`--values 1,,2` is a typo, not the list 1, 2."""
    with pytest.raises(sweep.SweepError, match='empty item'):
        sweep.parse_values(text)


@pytest.mark.timeout(120)
def test_sweep_of_one_element_of_a_list_parameter(tmp_path, rosmotor_bin):
    """
    `controller.sines_amplitudes[1]` sweeps that element; the others keep their values.

    From the command line with negative values, as users write them (`--values -0.1,0.1`).
    """
    base = config.load(None, [('controller.reference', 'sines')])['controller']
    items = sweep.sweep_configs('controller.sines_amplitudes[1]', [0.0, 0.25], duration=0.2,
                                overrides=[('controller.reference', 'sines')])
    amps = [c['controller']['sines_amplitudes'] for _, _, c in items]
    first = base['sines_amplitudes']
    assert amps == [[first[0], 0.0] + first[2:], [first[0], 0.25] + first[2:]]
    rows, _ = sweep.run_configs([c for _, _, c in items])
    assert rows[0]['rms_tracking_error'] != rows[1]['rms_tracking_error']
    out = tmp_path / 'sw'
    p = subprocess.run([rosmotor_bin, 'sweep', '--param', 'controller.sines_amplitudes[1]',
                        '--values', '-0.1,0.1', '--set', 'controller.reference=sines',
                        '--duration', '0.2', '--out', str(out), '--quiet', '--jobs', '1'],
                       capture_output=True, text=True, timeout=110)
    assert p.returncode == 0, p.stderr
    res = json.loads((out / 'sweep.json').read_text())
    assert [r['value'] for r in res['table']] == [-0.1, 0.1]


@pytest.mark.timeout(60)
@pytest.mark.parametrize('param, words', [
    ('controller.sines_amplitudes', 'sweep one element of it, e.g. '
     'controller.sines_amplitudes[0]'),
    ('controller.sines_amplitudes[9]', 'indices 0 to'),
    ('controller.sines_amplitudes[x]', 'whole number'),
    ('ii_observer.k1[0]', 'only a list of numbers'),
])
def test_bad_element_sweeps_are_one_line(tmp_path, rosmotor_bin, param, words):
    """A list without an index, an index beyond it, an index on a scalar: one line each."""
    p = subprocess.run([rosmotor_bin, 'sweep', '--param', param, '--values', '1',
                        '--out', str(tmp_path / 'o'), '--quiet'],
                       capture_output=True, text=True, timeout=50)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], p.stderr
    assert not (tmp_path / 'o').exists()


@pytest.mark.timeout(60)
@pytest.mark.parametrize('argv', [['--values', '-5,10'], ['--values', '-5'],
                                  ['--values', '-1:1:3']])
def test_negative_values_are_values_not_flags(argv):
    """`--values -5,10` is read as the values -5 and 10, as users write them."""
    from rosmotor.cli import common, main
    args = main.build_parser().parse_args(common.join_negative_values(
        ['sweep', '--param', 'plant.x1_0'] + argv + ['--out', 'o']))
    assert sweep.parse_values(args.values)[0] < 0
    assert common.join_negative_values(['--param', '-x']) == ['--param', '-x']


@pytest.mark.timeout(60)
@pytest.mark.parametrize('command', ['sweep', 'grid'])
@pytest.mark.parametrize('jobs', ['0', '-3'])
def test_jobs_below_one_is_refused(tmp_path, rosmotor_bin, command, jobs):
    """`--jobs 0` and `--jobs -3` are refused in one line, before anything runs."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text('- observer: ii_observer\n  duration: 0.1\n')
    args = (['grid', str(grid)] if command == 'grid' else
            ['sweep', '--param', 'ii_observer.k1', '--values', '1,2', '--duration', '0.1'])
    p = subprocess.run([rosmotor_bin] + args + ['--jobs', jobs, '--out', str(tmp_path / 'o'),
                                                '--quiet'],
                       capture_output=True, text=True, timeout=50)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and '--jobs %s: must be at least 1' % jobs in lines[0], p.stderr
    assert not (tmp_path / 'o').exists()


SWEEP = ['sweep', '--param', 'ii_observer.k1', '--values', '1,2', '--duration', '0.2',
         '--quiet', '--jobs', '1']


@pytest.mark.timeout(120)
def test_second_sweep_into_the_same_out_is_refused_before_it_computes(tmp_path, rosmotor_bin):
    """The first sweep's files stay; the second is refused at once (it would run for hours)."""
    out = tmp_path / 'sw'
    p = subprocess.run([rosmotor_bin] + SWEEP + ['--out', str(out)], capture_output=True,
                       text=True, timeout=100)
    assert p.returncode == 0, p.stderr
    before = {n: (out / n).read_bytes() for n in sweep.OUTPUTS}
    long_sweep = [a if a != '0.2' else '1e5' for a in SWEEP]
    p = subprocess.run([rosmotor_bin] + long_sweep + ['--out', str(out)], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and 'already holds sweep.json, sweep.md, sweep.png' in lines[0]
    assert {n: (out / n).read_bytes() for n in sweep.OUTPUTS} == before
    (tmp_path / 'file').write_text('x')
    p = subprocess.run([rosmotor_bin] + long_sweep + ['--out', str(tmp_path / 'file')],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and 'is a file' in p.stderr


@pytest.mark.timeout(120)
def test_sweep_on_a_disk_full_from_the_start(tmp_path, capsys, monkeypatch):
    """No room for sweep.json: one line naming it and the cause, exit 4, no 0-byte file."""
    from rosmotor.cli import main as cli
    real_open = open

    def full_open(path, mode='r', *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        if 'w' in mode:
            f.close()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return f
    monkeypatch.setattr(sweep, 'open', full_open, raising=False)
    out = tmp_path / 'sw'
    code = cli.main(SWEEP + ['--out', str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == sweep.EXIT_DISK == 4
    assert len(err) == 1, err
    assert str(out / 'sweep.json') in err[0] and 'No space left on device' in err[0]
    assert 'nothing written' in err[0]
    assert os.listdir(out) == []


@pytest.fixture
def tiny_disk(tmp_path):
    """A real 16 kB tmpfs (root only; skipped otherwise), unmounted afterwards."""
    yield from mounted_tmpfs(tmp_path / 'tiny', '16k')


@pytest.mark.timeout(180)
def test_sweep_on_a_real_full_disk_keeps_the_table(tiny_disk, rosmotor_bin):
    """
    The figure does not fit: exit 4, one line; sweep.json holds every run, whole.

    Then a disk already full: exit 4 again, and no empty sweep.json is left behind.
    """
    out = tiny_disk / 'sw'
    p = subprocess.run([rosmotor_bin] + SWEEP + ['--out', str(out)], capture_output=True,
                       text=True, timeout=150)
    assert p.returncode == 4, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in p.stderr, p.stderr
    assert str(out / 'sweep.png') in lines[0] and 'No space left on device' in lines[0]
    assert 'written: %s' % (out / 'sweep.json') in lines[0]
    assert sorted(os.listdir(out)) == ['sweep.json', 'sweep.md']
    assert len(json.loads((out / 'sweep.json').read_text())['runs']) == 2
    with pytest.raises(OSError) as e:
        with open(tiny_disk / 'filler', 'wb') as f:
            while True:
                f.write(b'\0' * 4096)
                f.flush()
    assert e.value.errno == errno.ENOSPC
    out2 = tiny_disk / 'sw2'
    p = subprocess.run([rosmotor_bin] + SWEEP + ['--out', str(out2)], capture_output=True,
                       text=True, timeout=150)
    assert p.returncode == 4, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (out2 / 'sweep.json').exists()
    assert not [n for n in os.listdir(out2) if n.startswith('.')]
