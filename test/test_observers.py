"""
Observers are plugins: the registry, the schema derived from it, the EKF in every loop.

The EKF runs through the same interface as I&I and SM: in the reference loop,
in the batch (one trace per run), and in the graph (multi-process and composed,
bags equal to the reference loop's byte for byte).
"""
import math
import os

import numpy as np
import pytest

from graphutil import assert_same_bag, rosmotor, scalar_rows as _scalar, simulated_run
from rosmotor import config
from rosmotor.analysis import sweep
from rosmotor.observers import registry
from rosmotor.observers.base import Observer, ObserverError
from rosmotor.wire.bag import Run

SIGNALS = ('y', 'x1', 'x2', 'u', 'r', 'xh1', 'xh2', 'th1', 'th2')
THREE = ['ii_observer', 'sm_observer', 'ekf_observer']


def simulate_batch(cfgs, **kw):
    [res] = sweep.simulate_batch(cfgs, **kw)
    return res


def _cfg(duration, *over):
    return config.load(None, [('sim_clock.duration', duration),
                              ('controller.observers', THREE)] + list(over))


@pytest.mark.timeout(60)
def test_registry_lists_rosmotors_observers_with_their_declarations():
    assert registry.names()[:3] == tuple(THREE)
    assert [registry.label(n) for n in THREE] == ['I&I', 'SM', 'EKF']
    for name in THREE:
        cls = registry.get(name)
        assert issubclass(cls, Observer) and cls.name == name and cls.states
        # The schema and the configuration come from the declaration.
        for pname, decl in cls.parameters.items():
            spec = config.SCHEMA[name][pname]
            assert spec.kind == decl.kind and spec.description == decl.description
        shared = {'dt', 'substeps', 'vartheta'}
        assert set(config.load()[name]) == set(cls.parameters) | shared
    with pytest.raises(ObserverError, match="unknown observer 'kalman'"):
        registry.get('kalman')
    with pytest.raises(config.ConfigError, match='r = 0.0: must be a finite number > 0'):
        config.load(None, [('ekf_observer.r', 0.0)])


@pytest.mark.timeout(120)
def test_ekf_batch_equals_the_scalar_loop():
    """The EKF's array component follows the scalar filter, active or standby."""
    cfgs = [
        _cfg(2.0, ('controller.active_observer', 'ekf_observer'), ('plant.noise', 3e-4),
             ('plant.seed', 3)),
        _cfg(2.0, ('controller.active_observer', 'ekf_observer'), ('ekf_observer.r', 1e-7),
             ('controller.reference', 'sines')),
        _cfg(2.0, ('plant.noise', 3e-4), ('plant.seed', 4)),
    ]
    res = simulate_batch(cfgs, record=SIGNALS, record_every=1)
    assert not res.diverged.any()
    for i, cfg in enumerate(cfgs):
        ref = _scalar(cfg)
        for j, name in enumerate(SIGNALS):
            np.testing.assert_allclose(res.series[name][:, i], ref[:, j], rtol=1e-9,
                                       atol=1e-9, err_msg='run %d, %s' % (i, name))
    assert np.isfinite(res.metrics['rms_velocity_error.ekf_observer']).all()


@pytest.mark.timeout(120)
def test_batch_metrics_are_those_of_the_runs_compared_one_by_one():
    """The batch's metrics of EKF runs are the comparison's metrics of each run."""
    from rosmotor.analysis import metrics
    cfgs = [_cfg(1.5, ('plant.noise', 3e-4), ('plant.seed', s),
                 ('controller.active_observer', o)) for s, o in ((0, 'ii_observer'),
                                                                 (1, 'ekf_observer'))]
    res = simulate_batch(cfgs, record=SIGNALS, window_start=0.5)
    for i, cfg in enumerate(cfgs):
        m = metrics.run_metrics(simulated_run(cfg, 'run'), window_start=0.5)
        for key in ('rms_tracking_error', 'rms_velocity_error', 'chattering'):
            assert res.metrics[key][i] == m[key], key
        for o in THREE:
            assert res.metrics['rms_velocity_error.%s' % o][i] == \
                m['per_observer'][o]['rms_velocity_error']


@pytest.mark.graph
@pytest.mark.timeout(300)
@pytest.mark.parametrize('mode', [[], ['--composed']], ids=['multi-process', 'composed'])
def test_ekf_through_the_graph_equals_the_reference(mode, tmp_path, ros_env):
    # The EKF starts, and a scheduled swap hands over to I&I at 1 s and back at 1.5 s.
    run = ['--observer', 'ekf_observer', '--noise', '3e-4', '--duration', '2', '--quiet',
           '--param', 'controller.swap_schedule=1.0:ii_observer, 1.5:ekf_observer']
    ref, bag = str(tmp_path / 'ref'), str(tmp_path / 'g')
    rosmotor(['reference', '--bag', ref] + run, ros_env)
    rosmotor(['launch', '--bag', bag] + run + mode, ros_env)
    assert_same_bag(ref, bag)
    r = Run(bag)
    assert r.config['controller']['observers'] == THREE
    frames = r.series('/controller/torque')['frame_id']
    assert set(frames[:1000]) == set(frames[1500:]) == {'ekf_observer'}
    assert set(frames[1000:1500]) == {'ii_observer'}
    assert len(r.raw['/ekf_observer/parameters']) == 2000


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_ekf_reestimation_and_sweep(tmp_path, ros_env):
    src, rep = str(tmp_path / 'src'), str(tmp_path / 'rep')
    rosmotor(['reference', '--bag', src, '--observer', 'ekf_observer', '--noise', '3e-4',
              '--duration', '1', '--quiet'], ros_env)
    # With the recorded parameters the re-estimation is the recorded estimate, bit for bit.
    rosmotor(['replay', src, '--observer', 'ekf_observer', '--bag', rep, '--quiet'], ros_env)
    a, b = Run(src), Run(rep)
    for topic in ('/ekf_observer/estimate', '/ekf_observer/parameters'):
        assert a.raw[topic] == b.raw[topic]
    out = str(tmp_path / 'sweep')
    r = rosmotor(['sweep', '--param', 'ekf_observer.r', '--values', '1e-8,1e-6',
                  '--duration', '1', '--noise', '3e-4', '--out', out, '--quiet'], ros_env)
    assert '2 runs' in r.stdout
    assert os.path.isfile(os.path.join(out, 'sweep.json'))


@pytest.mark.timeout(300)
@pytest.mark.parametrize('active', ['ii_observer', 'sm_observer'])
def test_a_non_finite_estimate_of_any_observer_stops_the_run(active, monkeypatch, tmp_path):
    """rosmotor checks every observer's outputs: active or standby, the run stops, named."""
    from rosmotor.core.loop import DivergenceError
    from rosmotor.sim import reference
    from rosmotor.wire.bag import Run
    real = registry.get('sm_observer').output

    def output(k, x, p, y, est):
        real(k, x, p, y, est)
        if k == 500:
            est[2] = math.nan        # a plugin that forgot to check its own outputs
    monkeypatch.setattr(registry.get('sm_observer'), 'output', staticmethod(output))
    cfg = config.load(None, [('sim_clock.duration', 1.0), ('controller.active_observer', active)])
    tr = reference.trace(cfg)
    assert tr.ticks == 500 and str(tr.error).startswith(
        'sm_observer diverged at tick 500 (t = 0.5 s): th1 = nan'), tr.error
    bag = str(tmp_path / 'bag')
    with pytest.raises(DivergenceError, match='sm_observer diverged at tick 500'):
        reference.run_to_bag(cfg, bag)
    assert len(Run(bag).raw['/sm_observer/estimate']) == 500
