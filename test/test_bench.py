"""`rosmotor bench --quick`: completes, prints every row, writes the report."""
import json
import math
import re
import subprocess

import pytest


ROW_LABELS = (
    'ping-pong round trip', 'lockstep skeleton', 'lockstep skeleton + recorder sink',
    'product graph', 'core compute', 'first run, fresh process', 'reference loop',
    'python-control', 'rosmotor loop alone', 'plain-Python scalar loop',
    'batch sweep', 'linearity', 'paper report: comparison', 'paper report: batch runs',
    '`rosmotor paper` estimate', 'graph on one host', 'the same graph on two hosts',
)
RATIO_LABELS = (
    'product / skeleton, multi-process', 'product / skeleton, composed',
    'composed / multi-process, product', "core per tick, the nodes' components one by one [us]",
    'core per tick, whole tick compiled [us]', 'scalar loop',
    'python-control (RK45) / `rosmotor reference` (bag), wall',
    'python-control (RK45) / rosmotor loop alone (no bag), wall',
    'python-control (RK45) / `rosmotor reference` (bag), wall',
    'python-control (RK45) / rosmotor loop alone (no bag), wall',
    'steady ticks/s', 'wall time ratio', 'peak RSS', '`rosmotor paper` estimate, multi-process',
    '`rosmotor paper` estimate, composed',
)


@pytest.mark.graph
@pytest.mark.timeout(600)
def test_bench_quick(tmp_path, ros_env, rosmotor_bin):
    out = tmp_path / 'bench.md'
    r = subprocess.run([rosmotor_bin, 'bench', '--quick', '--out', str(out)], env=ros_env,
                       capture_output=True, text=True, timeout=540, cwd=str(tmp_path))
    assert r.returncode == 0, 'bench failed (%d):\n%s\n%s' % (r.returncode, r.stdout, r.stderr)
    for label in ROW_LABELS + RATIO_LABELS:
        assert label in r.stdout, 'row %r not printed:\n%s' % (label, r.stdout)
    md = out.read_text()
    assert '`rosmotor bench --quick --out %s`' % out in md
    assert '| measurement | layout | result | per tick / hop |' in md
    assert 'Machine:' in md and 'cores' in md
    assert re.search(r'on \d{4}-\d\d-\d\d', md)
    assert '## Where the time goes' in md and '## Proposals' not in md
    assert json.loads((tmp_path / 'bench.json').read_text())['core']['us_per_tick'] > 0
    table = md.split('## Ratios and targets')[1].split('\n## ')[0]
    rows = [line.split('|')[1:-1] for line in table.splitlines() if line.startswith('| ')]
    rows = [[c.strip() for c in row] for row in rows if row[0].strip() != 'ratio']
    assert len(rows) >= len(RATIO_LABELS)
    for label, value, target, verdict in rows:
        v = float(value)
        assert math.isfinite(v) and v > 0, (label, value)
        if target:
            assert verdict.startswith(('holds', 'misses')), (label, verdict)
    for label in ROW_LABELS:
        assert label in md, label
    hosts = json.loads((tmp_path / 'bench.json').read_text())['hosts']
    assert hosts['one_host'] > 0
    if 'skipped' in hosts:   # no network namespaces here (as test_hosts skips): said so
        assert 'not measured: %s' % hosts['skipped'] in md, hosts
    else:
        assert hosts['two_hosts'] > 0 and 'two hosts / one host' in md, hosts


@pytest.mark.timeout(60)
@pytest.mark.parametrize('where', ['missing/bench.md', 'folder'])
def test_an_out_that_cannot_be_written_is_refused_before_measuring(tmp_path, where,
                                                                   rosmotor_bin):
    (tmp_path / 'folder').mkdir()
    r = subprocess.run([rosmotor_bin, 'bench', '--quick', '--out', str(tmp_path / where)],
                       capture_output=True, text=True, timeout=50, cwd=str(tmp_path))
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith('rosmotor: bench: --out %s: ' % (tmp_path / where))
    assert 'nothing was measured' in lines[0] and r.stdout == ''


def test_scalar_baseline_is_the_reference_loop():
    """The batch's baseline computes the paper scenario as the reference loop does."""
    from rosmotor.bench import compute
    from rosmotor.sim.reference import simulate
    last = {}
    simulate(compute.paper_config(0.5), lambda k, v: last.update(v))
    x1, x2, u = compute.scalar_loop(0.5)['final']
    assert x1 == pytest.approx(last['x1'], rel=1e-12, abs=1e-12)
    assert x2 == pytest.approx(last['x2'], rel=1e-12, abs=1e-12)
    assert u == pytest.approx(last['u'], rel=1e-12, abs=1e-12)


def test_steady_rate_skips_the_start():
    from rosmotor.bench.graph import steady_rate
    samples = [(0.0, 0), (5.0, 0), (6.0, 100), (7.0, 600), (8.0, 1100)]
    assert steady_rate(samples, 1100) == pytest.approx(500.0)


def test_profile_breakdown_charges_builtins_to_callers(tmp_path):
    import cProfile
    import pstats

    from rosmotor.bench import profiling
    from rosmotor.wire import msgs
    path = str(tmp_path / 'p.prof')
    data = msgs.measurement(5, 1.0)
    prof = cProfile.Profile()
    prof.runcall(lambda: [msgs.decode_joint_state(data) for _ in range(2000)])
    prof.dump_stats(path)
    b = profiling.breakdown(path)
    decode = 'CDR decode (rosmotor.wire.msgs)'
    # Expected from the raw statistics: the decoder's own time, plus the time
    # of the uncategorised callees (struct.unpack_from, ...) spent under it.
    st = pstats.Stats(path).stats
    cat = profiling._category
    own = sum(v[2] for f, v in st.items() if cat(f) == decode)
    under = sum(c[2] for f, v in st.items() if cat(f) is None
                for caller, c in v[4].items() if cat(caller) == decode)
    assert any(f[0] == '~' and cat(f) is None and any(cat(c) == decode for c in v[4])
               for f, v in st.items())
    assert under > 0.0
    assert b[decode] == pytest.approx(own + under)
