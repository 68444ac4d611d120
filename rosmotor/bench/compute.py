"""
In-process benchmarks: core, reference loop, batch sweep, scalar baseline, report.

The plain-Python scalar loop here is the batch's baseline, written apart from
rosmotor.core.
"""
import math
import os
import shutil
import tempfile
import time

from rosmotor.observers import registry


def paper_config(duration, overrides=()):
    """
    The paper scenario (config/paper.yaml) for ``duration`` simulated seconds.
    """
    from rosmotor import config as config_mod
    return config_mod.load(None, [('sim_clock.duration', float(duration))] + list(overrides))


def core_per_tick(ticks=10000):
    """
    Wall time per tick of plant + every observer + controller (rosmotor.core.loop).

    Runs the tick of SPEC section 3 with the paper's 10 RK4 substeps, timing
    each component.

    The same tick compiled as a whole (:func:`rosmotor.sim.reference.trace`,
    what the reference loop and small batches run) is timed too, over the
    same ticks.

    Returns
    -------
    dict
        ``ticks``, ``substeps``, ``us_per_tick`` (the nodes' components, called
        one by one from Python), ``us`` ``{component: us per tick}``,
        ``compiled_us_per_tick`` (the whole tick compiled) and ``warmup_s``,
        the first two ticks of a loop run before (in this process: loading the
        compiled code from its cache).
    """
    from rosmotor.config import parse_schedule
    from rosmotor.core.loop import Controller, Plant
    from rosmotor.observers import registry
    from rosmotor.sim.reference import simulate, trace
    cfg = paper_config(ticks * 1e-3)
    # The first ticks load (or compile) the compiled code: timed apart.
    t_warm = time.perf_counter()
    simulate(paper_config(0.002), lambda k, v: None)
    node_ticks(paper_config(0.002))     # and each component's compiled step
    warmup = time.perf_counter() - t_warm
    t0 = time.perf_counter()
    trace(cfg)
    compiled = time.perf_counter() - t0
    plant = Plant(cfg['plant'])
    names = list(cfg['controller']['observers'])
    observers = [(name, registry.make(name, cfg[name])) for name in names]
    ctl = Controller(cfg['controller'], parse_schedule(cfg['controller']['swap_schedule']))
    clock = time.perf_counter
    spent = dict.fromkeys(['plant'] + names + ['controller'], 0.0)
    u = y_prev = x2_prev = 0.0
    t_start = clock()
    for k in range(ticks):
        # Each component's compiled step called from Python, as each node calls it.
        t0 = clock()
        y = plant.step(k, u)
        x2 = plant.x[1]
        spent['plant'] += clock() - t0
        est = {}
        for name, o in observers:
            t1 = clock()
            est[name] = o.tick(k, y_prev, u, x2_prev, y)
            spent[name] += clock() - t1
        t3 = clock()
        active, _ = ctl.select(k)
        u = ctl.torque(k, y, est[active], ctl.reference(k))
        spent['controller'] += clock() - t3
        y_prev, x2_prev = y, x2
    total = clock() - t_start
    return {'ticks': ticks, 'substeps': cfg['plant']['substeps'],
            'us_per_tick': 1e6 * total / ticks, 'warmup_s': warmup,
            'compiled_us_per_tick': 1e6 * compiled / ticks,
            'us': {k: 1e6 * v / ticks for k, v in spent.items()}}


_FIRST_RUN = r"""
import sys, time
t0 = time.perf_counter()
from rosmotor import config
from rosmotor.bench.compute import node_ticks
from rosmotor.sim.reference import trace
t1 = time.perf_counter()
cfg = config.load(None, [('sim_clock.duration', 0.002)])
node_ticks(cfg)
t2 = time.perf_counter()
trace(cfg)
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2)
"""


def node_ticks(cfg):
    """
    The ticks of ``cfg`` by the components one by one, as the nodes step them.
    """
    from rosmotor.config import parse_schedule
    from rosmotor.core.loop import Controller, Plant
    plant, ctl = Plant(cfg['plant']), Controller(
        cfg['controller'], parse_schedule(cfg['controller']['swap_schedule']))
    observers = [registry.make(name, cfg[name]) for name in cfg['controller']['observers']]
    n = int(round(cfg['sim_clock']['duration'] / cfg['sim_clock']['dt']))
    u = y_prev = x2_prev = 0.0
    for k in range(n):
        y = plant.step(k, u)
        est = {o.name: o.tick(k, y_prev, u, x2_prev, y) for o in observers}
        active, _ = ctl.select(k)
        u = ctl.torque(k, y, est[active], ctl.reference(k))
        y_prev, x2_prev = y, plant.x[1]
    return n


def first_run():
    """
    Start-up cost of the compiled code, each in a fresh process: cold and warm cache.

    Times the import of the loop, its first two ticks by the components one
    by one (plant, every observer, controller: what a node pays at start, the
    compiled RK4s loaded) and the same two ticks by the whole run compiled
    (what ``rosmotor reference`` and a small batch pay at start), with an
    empty numba cache (compilation), again with that cache, and with
    ROSMOTOR_JIT=0 (the Python path, no numba).

    Returns
    -------
    dict
        ``{case: (import_s, node_ticks_s, whole_run_s)}`` for ``cold``,
        ``warm``, ``python``.
    """
    import subprocess
    import sys
    out = {}
    tmp = tempfile.mkdtemp(prefix='rosmotor-bench-jit-')
    try:
        for case, extra in (('cold', {}), ('warm', {}), ('python', {'ROSMOTOR_JIT': '0'})):
            env = dict(os.environ, ROSMOTOR_CACHE_DIR=tmp, **extra)
            r = subprocess.run([sys.executable, '-c', _FIRST_RUN], env=env, check=True,
                               capture_output=True, text=True, timeout=600)
            out[case] = tuple(float(v) for v in r.stdout.split())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def reference_loop(duration):
    """
    ``rosmotor reference``'s loop (rosmotor.sim.reference.run_to_bag), bag included.

    Returns
    -------
    dict
        ``ticks``, ``wall``, ``ticks_per_s``, ``wall_150s`` (extrapolated to the
        paper's 150 s run).
    """
    from rosmotor.sim.reference import run_to_bag
    cfg = paper_config(duration)
    tmp = tempfile.mkdtemp(prefix='rosmotor-bench-')
    try:
        t0 = time.perf_counter()
        n = run_to_bag(cfg, os.path.join(tmp, 'bag'))
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rate = n / wall
    return {'ticks': n, 'wall': wall, 'ticks_per_s': rate, 'wall_150s': 150000.0 / rate}


def _ii_scenario(duration):
    # The paper scenario with the I&I observer alone.
    return paper_config(duration, [('controller.observers', ['ii_observer']),
                                   ('controller.active_observer', 'ii_observer')])


def _loop_alone(cfg):
    # rosmotor.sim.reference.trace: the loop's every tick as arrays, without a bag.
    from rosmotor.sim.reference import trace
    t0 = time.perf_counter()
    n = trace(cfg).ticks
    return n, time.perf_counter() - t0


def python_control(duration):
    """
    The I&I loop by python-control's ``nlsys`` + ``input_output_response`` (RK45).

    This is what a control engineer would pick to see how the loop behaves, so
    rosmotor is timed against it on the paper scenario with one observer
    (I&I), in one run of the bench: ``rosmotor reference`` (the bag written)
    and the same loop alone (:func:`rosmotor.sim.reference.trace`, every
    tick's values as arrays, no bag).

    The problems differ. python-control integrates the *continuous* closed
    loop (plant, I&I observer and controller as one 5-state ODE, y = x1 and
    u(t) evaluated inside every RK45 stage, adaptive steps at scipy's default
    tolerances, the output at the 1 ms ticks only). rosmotor simulates the
    *sampled-data* loop of the SPEC: u and y held over each 1 ms control
    period (zero-order hold), plant and observer each by 10 fixed RK4
    substeps per period, every tick's nine messages encoded as CDR and, for
    ``rosmotor reference``, written to an MCAP bag. The right-hand sides are
    the same functions of :mod:`rosmotor.core.models` in both.

    Returns
    -------
    dict
        ``duration``, ``python_control_wall``, ``reference_wall`` (bag
        written), ``loop_wall`` (no bag), the ratios ``reference_ratio`` and
        ``loop_ratio`` (python-control's wall over rosmotor's, > 1: rosmotor is
        faster), each wall also extrapolated to 150 s (``*_150s``), the
        ``version`` of python-control and ``rms`` (r - x1 over the last 10 s of
        the python-control run; None if not covered).
    """
    import control as ct
    import numpy as np

    from rosmotor.core import profiles
    from rosmotor.core.models import control as control_law
    from rosmotor.core.models import ControlParams, ii_f, ii_velocity_and_parameters, IIParams
    from rosmotor.core.models import plant_f, PlantParams
    from rosmotor.sim.reference import run_to_bag
    cfg = _ii_scenario(duration)
    pc, oc, cc = cfg['plant'], cfg['ii_observer'], cfg['controller']
    pp = PlantParams(pc['theta1'], pc['theta2'], pc['vartheta'])
    ip = IIParams(oc['k1'], oc['vartheta'])
    cp = ControlParams(cc['alpha1'], cc['alpha2'], cc['vartheta'])
    profile = profiles.make(cc['reference'], cc['reference_value'],
                            cc['sines_amplitudes'], cc['sines_frequencies'])

    def closed_loop(t, x, u_in, params):
        y = x[0]
        xh2, th1, th2 = ii_velocity_and_parameters(x[2:], y, ip)
        r, dr, ddr = profile(t)
        u = control_law(y, xh2, th1, th2, r, dr, ddr, cp)
        return plant_f(t, x[:2], (u,), pp) + ii_f(t, x[2:], (y, u), ip)

    sys_ = ct.nlsys(closed_loop, None, inputs=0, states=5, name='ii_loop')
    dt = cfg['sim_clock']['dt']
    n = int(round(duration / dt))
    T = np.arange(n) * dt
    x0 = [pc['x1_0'], pc['x2_0'], oc['x2I_0'], oc['theta1I_0'], oc['theta2I_0']]
    t0 = time.perf_counter()
    resp = ct.input_output_response(sys_, T, 0, x0, solve_ivp_method='RK45')
    pc_wall = time.perf_counter() - t0
    x1 = resp.states[0]
    window = T >= T[-1] - 10.0
    rms = None
    if T[-1] >= 10.0:
        r = np.array([profile(t)[0] for t in T[window]])
        rms = float(np.sqrt(np.mean((r - x1[window]) ** 2)))
    tmp = tempfile.mkdtemp(prefix='rosmotor-bench-')
    try:
        t0 = time.perf_counter()
        run_to_bag(cfg, os.path.join(tmp, 'bag'))
        ref_wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _, loop_wall = _loop_alone(cfg)
    scale = 150.0 / duration
    return {'duration': duration, 'version': ct.__version__, 'rms': rms,
            'python_control_wall': pc_wall, 'reference_wall': ref_wall, 'loop_wall': loop_wall,
            'reference_ratio': pc_wall / ref_wall, 'loop_ratio': pc_wall / loop_wall,
            'python_control_150s': pc_wall * scale, 'reference_150s': ref_wall * scale,
            'loop_150s': loop_wall * scale}


# -- the scalar baseline: one run, plain floats, the math module -------------

def _plant(x, u, th1, th2, vt):
    return (x[1], -th1 * x[1] - th2 * math.tanh(vt * x[1]) + u)


def _logcosh(z):
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - math.log(2.0)


def _ii_out(x, y, k1, vt):
    xh2 = x[0] + k1 * y
    th1 = x[1] - vt / (2.0 * k1) * xh2 ** 2
    th2 = x[2] - _logcosh(vt * xh2) / k1
    return xh2, th1, th2


def _ii(x, y, u, k1, vt):
    xh2, th1, th2 = _ii_out(x, y, k1, vt)
    tz = math.tanh(vt * xh2)
    dx2 = -(th1 + k1) * xh2 - th2 * tz + u
    g = vt / k1 * (dx2 + k1 * xh2)
    return (dx2, g * xh2, g * tz)


def _sign(z):
    return 1.0 if z > 0 else (-1.0 if z < 0 else 0.0)


def _sm(x, y, u, x2, c1, c2, tb1, tb2, vt):
    xh1, xh2, d1, d2, g11, g12, g22 = x
    e = y - xh1
    s = _sign(e)
    phi1, phi2 = -xh2, -math.tanh(vt * x2)
    gp1 = g11 * phi1 + g12 * phi2
    gp2 = g12 * phi1 + g22 * phi2
    w = -(phi1 * d1 + phi2 * d2) + c1 * s
    return (xh2 + c2 * math.sqrt(abs(e)) * s, u + phi1 * tb1 + phi2 * tb2 + c1 * s,
            gp1 * w, gp2 * w, -gp1 * gp1, -gp1 * gp2, -gp2 * gp2)


def _rk4(f, x, dt, substeps, *args):
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, *args)
        k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)], *args)
        k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)], *args)
        k4 = f([a + h * b for a, b in zip(x, k3)], *args)
        x = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e)
             for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    return x


def _ref(t):
    if t < 50.0:
        return 1.0, 0.0
    if t < 90.0:
        return 1.5, 0.0
    if t < 110.0:
        return 1.5 - (t - 90.0) / 20.0, -0.05
    return 0.5, 0.0


def scalar_loop(duration, dt=1e-3, substeps=10):
    """
    The paper scenario (noise-free, I&I active, SM in standby) in plain Python.

    The baseline of the batch: one run, floats and ``math``, a textbook RK4
    over lists with the same substeps; written apart from rosmotor.core.

    Returns
    -------
    dict
        ``ticks``, ``wall``, ``run_s_per_s`` (simulated seconds per wall
        second), ``final`` (x1, x2, u at the last tick).
    """
    th1, th2, vt = 0.4, 1.0, 100.0
    k1 = 1.0
    c1, c2, tb1, tb2 = 0.5, 25.0, 0.2, 0.5
    a1, a2 = 0.49, 1.4
    n = int(round(duration / dt))
    x = [0.1, 0.5]
    xi = [0.0, 0.0, 0.0]
    xs = [0.0, 0.1, -0.5 - tb1, -9.306852821501208 - tb2, 500.0, 0.0, 500.0]
    u = y_prev = x2_prev = 0.0
    t0 = time.perf_counter()
    for k in range(n):
        if k:
            x = _rk4(_plant, x, dt, substeps, u, th1, th2, vt)
            xi = _rk4(_ii, xi, dt, substeps, y_prev, u, k1, vt)
            xs = _rk4(_sm, xs, dt, substeps, y_prev, u, x2_prev, c1, c2, tb1, tb2, vt)
        y = x[0]
        xh2, e1, e2 = _ii_out(xi, y, k1, vt)
        r, dr = _ref(k * dt)
        u = e1 * xh2 + e2 * math.tanh(vt * xh2) - a1 * (y - r) - a2 * (xh2 - dr)
        y_prev, x2_prev = y, x[1]
    wall = time.perf_counter() - t0
    return {'ticks': n, 'wall': wall, 'run_s_per_s': n * dt / wall,
            'final': (x[0], x[1], u)}


def batch_sweep(runs, duration, jobs=1):
    """
    Throughput of the batch (rosmotor.analysis.sweep.run_configs).

    ``runs`` paper-scenario runs with the I&I gain k1 spread over [0.5, 2], all
    observers, run in ``jobs`` worker processes.

    Returns
    -------
    dict
        ``runs``, ``duration``, ``jobs``, ``wall``, ``run_s_per_s``.
    """
    from rosmotor.analysis.sweep import run_configs
    k1 = '%s.k1' % registry.by_label('I&I')
    cfgs = [paper_config(duration, [(k1, 0.5 + 1.5 * i / max(1, runs - 1))])
            for i in range(runs)]
    _, stats = run_configs(cfgs, jobs=jobs)
    return {'runs': runs, 'duration': duration, 'jobs': jobs, 'wall': stats['wall'],
            'run_s_per_s': stats['throughput']}


def paper_bags(out_dir, duration):
    """
    The paper runs (each paper observer, noise-free and noisy) by the reference loop.
    """
    from rosmotor.analysis.report import paper_configs
    from rosmotor.sim.reference import run_to_bag
    bags = []
    for name, cfg in paper_configs(overrides=[('sim_clock.duration', duration)]):
        bags.append(os.path.join(out_dir, name))
        run_to_bag(cfg, bags[-1])
    return bags


def report_time(durations, extras_duration, jobs=None):
    """
    Wall time of the paper report (``paper_report``), extrapolated to 150 s runs.

    The comparison (bags read, metrics, figures) is timed on the paper's bags
    of each of the two ``durations`` (recorded first by the reference loop,
    not timed) and a line ``a + b * duration`` through the two points gives
    its cost at 150 s: the time measured at 150 s when the last duration is
    150 (the full plan), since the figures' cost does not grow in proportion
    to the run. The batch runs beyond the paper (the report's
    Monte-Carlo and persistent-excitation section, the same configurations
    and jobs) are timed at ``extras_duration`` and scaled by ticks, as the
    batch costs the same per tick throughout a run.

    Returns
    -------
    dict
        ``points`` ``[(duration, wall), ...]`` of the comparison, ``compare_150s``,
        ``extras`` ``(duration, wall, runs)``, ``extras_150s``, ``wall_150s``, ``jobs``.
    """
    import matplotlib
    matplotlib.use('Agg')
    from rosmotor.analysis import figures  # noqa: F401  (imports outside the timing)
    from rosmotor.analysis.report import beyond_configs, paper_report
    from rosmotor.analysis.sweep import simulate_batch
    jobs = jobs or os.cpu_count() or 1
    points = []
    for d in durations:
        tmp = tempfile.mkdtemp(prefix='rosmotor-bench-')
        try:
            bags = paper_bags(tmp, d)
            t0 = time.perf_counter()
            paper_report(bags, os.path.join(tmp, 'report'), extras=False)
            points.append((d, time.perf_counter() - t0))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    (d1, w1), (d2, w2) = points[0], points[-1]
    per = max(0.0, (w2 - w1) / (d2 - d1))
    compare = max(0.0, w1 - per * d1) + per * 150.0
    from rosmotor.analysis.report import PAPER_EXTRAS_DURATION, PAPER_SEEDS
    cfgs = [c for *_, c in beyond_configs(seeds=PAPER_SEEDS, duration=extras_duration)]
    n = int(round(extras_duration / cfgs[0]['sim_clock']['dt']))
    t0 = time.perf_counter()
    simulate_batch(cfgs, jobs=jobs, record=('x1', 'x2', 'r', 'xh2', 'th1', 'th2'),
                   record_every=max(1, n // 1500))
    w_extras = time.perf_counter() - t0
    # `rosmotor paper` runs these for PAPER_EXTRAS_DURATION simulated seconds.
    extras = w_extras * PAPER_EXTRAS_DURATION / extras_duration
    return {'points': points, 'compare_150s': compare, 'compare_per_sim_s': per,
            'extras': (extras_duration, w_extras, len(cfgs)), 'extras_150s': extras,
            'wall_150s': compare + extras, 'jobs': jobs}
