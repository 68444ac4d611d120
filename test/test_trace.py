"""
The compiled whole run (rosmotor.sim.reference.trace) against the same run in Python.
"""
import numpy as np
import pytest

from rosmotor import config
from rosmotor.core import profiles
from rosmotor.core.loop import compiled, plant_step
from rosmotor.core.noise import Noise
from rosmotor.observers import registry
from rosmotor.sim import reference

ALL = ['ii_observer', 'sm_observer', 'ekf_observer']


def _cfg(duration, *overrides):
    return config.load(None, [('sim_clock.duration', duration)] + list(overrides))


def _python(cfg, monkeypatch):
    # The same run, in Python.
    return reference.trace(cfg, compiled=False)


def _run_of(cfg):
    # The compiled run the reference loop uses for cfg.
    plant, obs, ctl = reference._components(cfg)
    return reference._compiled_run([o.step_function() for _, o in obs], obs, plant, ctl)


def _same(a, b):
    assert a.ticks == b.ticks
    assert np.array_equal(a.values, b.values, equal_nan=True)
    assert np.array_equal(a.refs, b.refs) and np.array_equal(a.active, b.active)
    assert np.array_equal(a.changed, b.changed)


CASES = {
    'paper noisy': (('plant.noise', 3e-4),),
    'gaussian noise': (('plant.noise', 1e-3), ('plant.noise_model', 'gaussian'),
                       ('plant.seed', 7)),
    'swaps': (('controller.swap_schedule', '0.4:sm_observer, 1.1:ii_observer'),
              ('plant.noise', 3e-4)),
    'sines, SM sign from its estimate': (('controller.reference', 'sines'),
                                         ('sm_observer.velocity_sign_source', 'estimate'),
                                         ('controller.active_observer', 'sm_observer')),
    'one observer': (('controller.observers', ['sm_observer']),
                     ('controller.active_observer', 'sm_observer')),
    'EKF with the others, swaps': (('controller.observers', ALL), ('plant.noise', 3e-4),
                                   ('controller.swap_schedule',
                                    '0.3:ekf_observer, 0.9:sm_observer, 1.2:ekf_observer')),
    'EKF alone, gaussian noise': (('controller.observers', ['ekf_observer']),
                                  ('controller.active_observer', 'ekf_observer'),
                                  ('plant.noise', 1e-3), ('plant.noise_model', 'gaussian')),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize('case', sorted(CASES))
def test_compiled_run_is_the_python_loop_bit_for_bit(case, monkeypatch):
    """Every value of every tick equals the Python loop's, the nodes' floats."""
    cfg = _cfg(1.5, *CASES[case])
    fast, slow = reference.trace(cfg), _python(cfg, monkeypatch)
    assert _run_of(cfg).is_compiled, 'not compiled'

    assert fast.error is None and fast.ticks == 1500
    _same(fast, slow)


@pytest.mark.timeout(300)
@pytest.mark.parametrize('overrides', [
    (('ii_observer.k1', 3000.0), ('controller.observers', ['ii_observer'])),
    (('ii_observer.x2I_0', 1e200), ('controller.observers', ['ii_observer'])),
    (('sm_observer.c1', 1e6), ('sm_observer.c2', 1e7)),
    (('plant.x2_0', 1e308),),
    (('controller.alpha1', 1e300), ('plant.x1_0', 1e10)),
    (('controller.observers', ['ekf_observer']), ('controller.active_observer', 'ekf_observer'),
     ('ekf_observer.xh2_0', 1e200)),
    (('controller.observers', ALL), ('controller.active_observer', 'ekf_observer'),
     ('ekf_observer.p0', [1e200, 1e200, 1e200, 1e200]), ('plant.noise', 3e-4)),
], ids=['I&I state', 'I&I estimate', 'SM', 'plant', 'controller', 'EKF', 'EKF later'])
def test_divergence_is_named_as_the_python_loop_names_it(overrides, monkeypatch):
    """Same tick, component, variable and value; the ticks before it are kept."""
    cfg = _cfg(1.0, *overrides)
    fast, slow = reference.trace(cfg), _python(cfg, monkeypatch)
    assert fast.error is not None and slow.error is not None
    assert str(fast.error) == str(slow.error)
    assert (fast.error.node, fast.error.tick, fast.error.variable) == (
        slow.error.node, slow.error.tick, slow.error.variable)
    _same(fast, slow)
    with pytest.raises(type(slow.error), match='diverged at tick %d' % slow.error.tick):
        reference.simulate(cfg, lambda k, v: None)


@pytest.mark.timeout(300)
def test_an_observer_numba_cannot_compile_takes_the_python_loop(monkeypatch, capfd):
    """
    An observer numba refuses (a plain-Python plugin): the same numbers, one line naming it.

    Only that observer runs in Python: the tick calls the others' and the plant's
    compiled steps.
    """
    cfg = _cfg(0.5, ('plant.noise', 3e-4), ('controller.active_observer', 'sm_observer'))
    fast = reference.trace(cfg)
    real = registry.get('sm_observer').output

    def output(k, x, p, y, est):
        {}.setdefault('numba has no typed dict here', object())
        real(k, x, p, y, est)
    monkeypatch.setattr(registry.get('sm_observer'), 'output', staticmethod(output))
    capfd.readouterr()
    _same(reference.trace(cfg), fast)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if 'runs in Python' in ln]
    assert len(lines) == 1 and 'observer sm_observer' in lines[0], err
    assert 'numba cannot compile it (' in lines[0]
    run = _run_of(cfg)
    assert not run.is_compiled and run.fn is not run.py_func
    plant, obs, ctl = reference._components(cfg)
    steps = dict((name, o.compiled_step()) for name, o in obs)
    assert steps['ii_observer'].is_compiled and not steps['sm_observer'].is_compiled
    assert compiled(plant_step, 'the plant', plant.p, fixed_types=True).is_compiled
    _same(reference.trace(cfg), fast)
    assert 'runs in Python' not in capfd.readouterr().err     # once per run (and process)


@pytest.mark.timeout(120)
def test_simulate_reports_the_trace_tick_by_tick():
    """The on_tick dicts carry the trace's values, the active observer and the swaps."""
    cfg = _cfg(1.0, ('controller.swap_schedule', '0.5:sm_observer'), ('plant.noise', 3e-4))
    tr = reference.trace(cfg)
    seen = []
    n = reference.simulate(cfg, lambda k, v: seen.append((k, v)))
    assert n == len(seen) == tr.ticks == 1000
    k, v = seen[700]
    assert v['active'] == 'sm_observer' and not v['changed']
    assert [k for k, v in seen if v['changed']] == [0, 500]
    assert (v['y'], v['x1'], v['x2'], v['u']) == tuple(tr.values[700, :4])
    assert v['estimates']['ii_observer'] == tuple(tr.estimate('ii_observer')[700])
    assert (v['r'], v['dr'], v['ddr']) == tuple(tr.refs[700])
    assert reference.simulate(cfg, lambda k, v: None, stop=lambda: True) == 1


@pytest.mark.timeout(60)
@pytest.mark.parametrize('profile', [
    profiles.paper, profiles.make('sines', 0.5, [0.3, 0.2], [0.7, 2.1]),
    profiles.make('constant', 0.25)], ids=['paper', 'sines', 'constant'])
def test_profiles_over_arrays_equal_their_calls(profile):
    """The compiled evaluation gives each time's call, float for float (steps and ramp too)."""
    t = np.arange(120000) * 1e-3
    r, dr, ddr = profiles.evaluate(profile, t)
    want = [profile(k * 1e-3) for k in range(len(t))]
    assert list(zip(r.tolist(), dr.tolist(), ddr.tolist())) == want


@pytest.mark.timeout(30)
@pytest.mark.parametrize('model', ['paper', 'gaussian'])
def test_noise_draws_are_the_samples_draws(model):
    """draws(n) continues the sequence sample() consumes, across block edges."""
    a, b = Noise(model, 1e-3, 11), Noise(model, 1e-3, 11)
    first = [a.sample(2.0) for _ in range(5000)]
    d = np.concatenate([b.draws(3), b.draws(4093), b.draws(904)])
    assert first == [b._measure(2.0, x, 1e-3) for x in d.tolist()]
    assert a.sample(0.5) == b.sample(0.5)
    # One at a time and by arrays, mixed: within a block, across its edge, past it.
    mixed = [b.draw()] + b.draws(2).tolist() + [b.draw() for _ in range(4200)] \
        + b.draws(5000).tolist() + [b.draw()] + b.draws(0).tolist() + b.draws(7).tolist()
    assert [a.draw() for _ in range(len(mixed))] == mixed


@pytest.mark.timeout(120)
def test_a_compiled_run_numba_refuses_falls_back_with_the_same_numbers(monkeypatch, capfd):
    """A run numba cannot compile: the same function in Python, noise intact, said once."""
    cfg = _cfg(0.5, ('plant.noise', 3e-4), ('plant.seed', 3))
    want = reference.trace(cfg)
    real = reference.run_of
    calls = []

    def refusing(steps):
        run = real(steps)

        def refused(*args):
            calls.append(1)
            object()            # numba cannot compile this
            return run(*args)
        return refused
    monkeypatch.setattr(reference, 'run_of', refusing)
    monkeypatch.setattr(reference, '_RUNS', {})
    capfd.readouterr()
    _same(reference.trace(cfg), want)
    assert calls, 'the compiled run was not tried'
    (c,) = reference._RUNS.values()
    assert c.reason is not None and not c.is_compiled       # not tried again
    err = capfd.readouterr().err
    assert 'the run of plant, ii_observer, sm_observer and controller runs in Python' in err
    _same(reference.trace(cfg), want)
    monkeypatch.undo()
    _same(reference.trace(cfg), want)


def _joined(parts):
    # The blocks of a run as one trace.
    parts = list(parts)
    assert [p.start for p in parts] == [sum(q.ticks for q in parts[:i])
                                        for i in range(len(parts))]
    return reference.Trace(parts[0].observers, sum(p.ticks for p in parts),
                           np.vstack([p.values for p in parts]),
                           np.vstack([p.refs for p in parts]),
                           np.concatenate([p.active for p in parts]),
                           np.concatenate([p.changed for p in parts]), parts[-1].error)


@pytest.mark.timeout(300)
@pytest.mark.parametrize('compiled', [True, False], ids=['compiled', 'python'])
def test_blocks_carry_the_run_across_their_edges(compiled, monkeypatch):
    """A run in blocks of 333 ticks is the run in one piece, swaps and a divergence included."""
    cfg = _cfg(2.0, ('controller.observers', ALL), ('plant.noise', 3e-4),
               ('controller.swap_schedule', '0.333:ekf_observer, 0.999:sm_observer, '
                                            '1.5:ii_observer'))
    _same(_joined(reference.blocks(cfg, 333, compiled)), reference.trace(cfg, compiled))
    bad = _cfg(1.0, ('controller.observers', ['ekf_observer']),
               ('controller.active_observer', 'ekf_observer'),
               ('ekf_observer.p0', [1e200, 1e200, 1e200, 1e200]))
    parts = list(reference.blocks(bad, 4, compiled))
    whole = reference.trace(bad, compiled)
    assert whole.error is not None and str(parts[-1].error) == str(whole.error)
    assert all(p.error is None for p in parts[:-1])
    _same(_joined(parts), whole)


@pytest.mark.timeout(300)
def test_a_bag_written_in_blocks_is_the_bag_written_at_once(tmp_path, monkeypatch):
    """Block edges (between swaps, on a swap's tick) change no byte of the bag."""
    from rosmotor.wire.bag import RUN_FILE
    cfg = _cfg(3.0, ('plant.noise', 3e-4),
               ('controller.swap_schedule', '0.5:sm_observer, 1.0:ii_observer, 2.2:sm_observer'))
    # One name for both bags (in two folders): the MCAP file names it, and its CRCs cover it.
    one, two = tmp_path / 'one' / 'bag', tmp_path / 'two' / 'bag'
    one.parent.mkdir()
    two.parent.mkdir()
    reference.run_to_bag(cfg, str(one))
    monkeypatch.setattr(reference, '_BLOCK', 500)    # edges on the swaps at 500 and 1000 too
    seen = []
    n = reference.run_to_bag(cfg, str(two), progress=lambda done, total: seen.append(done))
    assert n == 3000 and seen == list(range(500, 3001, 500))
    for f in ('bag.mcap', RUN_FILE):
        assert (one / f).read_bytes() == (two / f).read_bytes(), f
