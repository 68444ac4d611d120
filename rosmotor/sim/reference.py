"""
The in-process reference loop (no ROS): SPEC section 3 exactly, recorded to a bag.

It writes the bag a graph run records, message for message; the graph's
integration tests compare against it.
"""
import contextlib
from typing import Any, NamedTuple, Tuple

import numpy as np

from rosmotor.config import parse_schedule, ticks
from rosmotor.core import profiles
from rosmotor.core.jit import Compiled, jit_enabled, say
from rosmotor.core.loop import (check_finite, Clock, compiled, Controller, DivergenceError,
                                Plant, plant_step, run_of, tick_of)
from rosmotor.core.models import control
from rosmotor.errors import RosmotorError
from rosmotor.observers import registry
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagWriter, describe_failure

#: Ticks computed (and written to a bag) at a time: memory stays bounded.
_BLOCK = 32768


class ComponentError(RosmotorError):
    """
    A component (an observer plugin, most likely) raised while computing a tick.
    """

    exit_code = 1

    def __init__(self, component, tick, error, dt):
        super().__init__('%s failed at tick %d (t = %.6g s): %s' % (
            component, tick, tick * dt, describe_failure(error)))
        self.component, self.tick, self.error = component, tick, error


class Trace(NamedTuple):
    """
    Every tick of a run of the reference loop, as arrays (one row per tick).

    Attributes
    ----------
    observers : tuple of str
        The running observers, in the configuration's order.
    ticks : int
        Ticks computed: all of them, or those before the one that diverged.
    values : numpy.ndarray
        ``(ticks, 4 + 4 * len(observers))``: y, x1, x2, u, then each observer's
        ``xh1, xh2, th1, th2``.
    refs : numpy.ndarray
        ``(ticks, 3)``: r, dr, ddr.
    active : numpy.ndarray
        Index into ``observers`` of the observer the controller used.
    changed : numpy.ndarray
        Whether the active observer changed at the tick (always at tick 0).
    error : DivergenceError or None
        What ended the run early.
    start : int
        The first row's tick (0 but for the blocks of :func:`blocks`).
    """

    observers: Tuple[str, ...]
    ticks: int
    values: Any
    refs: Any
    active: Any
    changed: Any
    error: Any
    start: int = 0

    def estimate(self, name):
        """
        ``(ticks, 4)`` array of one observer's estimates.
        """
        i = 4 + 4 * self.observers.index(name)
        return self.values[:, i:i + 4]


def _components(cfg):
    plant = Plant(cfg['plant'])
    obs = [(name, registry.make(name, cfg[name])) for name in cfg['controller']['observers']]
    return plant, obs, Controller(cfg['controller'],
                                  parse_schedule(cfg['controller']['swap_schedule']))


def _selections(ctl, k0, k1, observers):
    # The observer the controller uses at ticks k0 .. k1 - 1, and where it changes.
    active = np.empty(k1 - k0, dtype=np.int64)
    changed = np.zeros(k1 - k0, dtype=bool)
    if k0 == 0 and k1 > 0:
        changed[0] = True
    if ctl.pending is None and not ctl.schedule:
        active[:] = observers.index(ctl.active)
        return active, changed
    for k in range(k0, k1):
        name, ch = ctl.select(k)
        active[k - k0] = observers.index(name)
        changed[k - k0] |= ch
    return active, changed


def _pairs(items):
    # (a, (b, (c, ()))): the observers' parameters, of different types, for the run.
    out = ()
    for p in reversed(items):
        out = (p, out)
    return out


_RUNS = {}


def _compiled_run(steps, obs, plant, ctl):
    # The compiled run of these observer steps, one per set of steps (and parameter types).
    key = tuple(steps) + tuple(type(o.p) for _, o in obs)
    if key not in _RUNS:
        names = ', '.join(name for name, _ in obs)

        def refused(reason):
            # Name the observers numba cannot compile (their own lines), else the run.
            culprits = [name for name, o in obs if not _compiles(o)]
            if not culprits:
                say('the run of plant, %s and controller runs in Python: numba cannot '
                    'compile it (%s)' % (names, reason))
                return None
            # The others stay compiled: the tick runs in Python, over their compiled steps.
            return run_of([o.compiled_step() for _, o in obs],
                          compiled(plant_step, 'the plant', plant.p, fixed_types=True),
                          control)
        _RUNS[key] = Compiled(run_of(steps), 'the run of plant, %s and controller' % names,
                              (plant.p, ctl.p) + tuple(o.p for _, o in obs), refused)
    return _RUNS[key]


def _compiles(o):
    # Whether numba compiles the observer's step (one scratch call on copies).
    step = o.compiled_step()
    step(0, o.state.copy(), o.p, 0.0, 0.0, 0.0, 0.0, o.dt, o.substeps, np.zeros(4), False,
         False)
    return step.reason is None


class _Run:
    """
    The components' ticks by the run of :func:`rosmotor.core.loop.run_of`, a block at a time.

    The states stay in the components' arrays (updated in place), the held inputs
    in ``held``, so consecutive blocks compute what one block would.
    """

    def __init__(self, plant, obs, ctl, compiled=True):
        self.plant, self.obs, self.ctl = plant, obs, ctl
        self.steps = steps = [o.step_function() for _, o in obs]
        self.fn = _compiled_run(steps, obs, plant, ctl) if compiled else run_of(steps)
        self.xs = tuple(o.state for _, o in obs)
        self.ps = _pairs([o.p for _, o in obs])
        self.ests = tuple(o.est for _, o in obs)
        self.held = np.zeros(3)

    def step(self, k0, k1, active, refs):
        """
        Ticks ``k0 .. k1 - 1``: ``(values, ticks, error)``, rows valid up to ``ticks``.
        """
        plant, m = self.plant, k1 - k0
        draws = plant.noise.draws(m)
        out = np.full((m, 4 + 4 * len(self.obs)), np.nan)
        active = np.ascontiguousarray(active, dtype=np.int64)
        args = (plant.state, plant.p, draws, plant.noise.amplitude, plant.noise.kind, self.xs,
                self.ps, self.ests, self.held, active, refs[0], refs[1], refs[2], self.ctl.p,
                plant.dt, plant.substeps)
        start = self._states()
        try:
            # In Python, a divergence is named, not warned of (compiled code never warns).
            quiet = (contextlib.nullcontext() if getattr(self.fn, 'is_compiled', False)
                     else np.errstate(all='ignore'))
            with quiet:
                k, code = self.fn(k0, k1, *args, out)
        except Exception as e:  # noqa: B902 - a plugin's fault ends the run; its ticks stay
            # A tick's last column (the last observer's th2) is written last: the rows
            # that have it are the ticks done.
            done = int(np.argmax(np.isnan(out[:, -1]))) if np.isnan(out[:, -1]).any() else m
            out[done:] = np.nan
            who = self._culprit(e) or self._replay(start, k0, done, args) or 'the loop'
            return out, done, ComponentError(who, k0 + done, e, plant.dt)
        if code < 0:
            return out, m, None
        error = self._error(k, code, out[k - k0])
        out[k - k0:] = np.nan
        return out, k - k0, error

    def _culprit(self, error):
        # The observer whose own function raised (from the traceback), else the loop.
        codes = {}
        for name, o in self.obs:
            for fn in (type(o).advance_state, type(o).output):
                code = getattr(fn, '__code__', None)
                if code is not None:
                    codes[code] = name
        tb, found = error.__traceback__, None
        while tb is not None:
            found = codes.get(tb.tb_frame.f_code, found)
            tb = tb.tb_next
        return found

    def _states(self):
        # Copies of every state the run changes in place (to replay a failed block).
        return [a.copy() for a in (self.plant.state, self.held) + self.xs + self.ests]

    def _replay(self, start, k0, done, args):
        # Compiled code raised, with no Python frame to name: replay the block from its
        # start to the failing tick, then that tick in Python, whose traceback names it.
        for a, b in zip((self.plant.state, self.held) + self.xs + self.ests, start):
            a[:] = b
        scratch = np.full((done + 1, 4 + 4 * len(self.obs)), np.nan)
        try:
            with np.errstate(all='ignore'):
                self.fn(k0, k0 + done, *args, scratch)
                j = done
                tick_of(self.steps)(k0 + j, *args[:2], args[2][j], *args[3:9], args[9][j],
                                    args[10][j], args[11][j], args[12][j], *args[13:],
                                    scratch[j])
        except Exception as e:  # noqa: B902 - the same fault, now with its frames
            return self._culprit(e)
        return None

    def _error(self, k, code, row):
        # The DivergenceError of the run's code at tick k (the values are where it left them).
        n = len(self.obs)
        if code == 0:
            node, names, values = 'plant', Plant.NAMES, self.plant.x
        elif code == 1:
            node, names, values = 'plant', ('y',), (row[0],)
        elif code == 2 + 3 * n:
            node, names, values = 'controller', ('u',), (row[3],)
        else:
            i, c = divmod(code - 2, 3)
            return self.obs[i][1].divergence(k, c)
        try:
            check_finite(node, k, names, tuple(float(v) for v in values), self.plant.dt)
        except DivergenceError as e:
            return e
        raise RuntimeError('the run ended at tick %d without a non-finite value' % k)


def blocks(cfg, size, compiled=True):
    """
    :func:`trace` of ``cfg`` a block of ``size`` ticks at a time (memory bounded).

    ``compiled=False`` runs the same run in Python (the same floats).

    Yields
    ------
    Trace
        Consecutive blocks (``start`` is each one's first tick); the last
        ends at the run's end or at a divergence, kept in its ``error``.
    """
    observers = tuple(cfg['controller']['observers'])
    n = ticks(cfg)
    plant, obs, ctl = _components(cfg)
    runner = _Run(plant, obs, ctl, compiled and jit_enabled())
    for k0 in range(0, n, max(1, int(size))):
        k1 = min(n, k0 + size)
        active, changed = _selections(ctl, k0, k1, observers)
        refs = profiles.evaluate(ctl.profile, np.arange(k0, k1) * ctl.dt)
        values, done, error = runner.step(k0, k1, active, refs)
        yield Trace(observers, done, values[:done], np.column_stack(refs)[:done],
                    active[:done], changed[:done], error, k0)
        if error is not None:
            return


def trace(cfg, compiled=True):
    """
    Run the closed loop of ``cfg`` (SPEC section 3) and return every tick.

    The run (:func:`rosmotor.core.loop.run_of` of the components' steps) is
    compiled by numba; where numba cannot compile an observer, or with
    ``compiled=False``, the same function runs in Python, with the same floats.
    :func:`blocks` gives the same ticks a block at a time.

    Returns
    -------
    Trace
        The ticks; a divergence ends it early and is kept in ``error``.
    """
    return next(blocks(cfg, max(1, ticks(cfg)), compiled))


def simulate(cfg, on_tick, stop=None):
    """
    Run the closed loop of ``cfg``; call ``on_tick(k, values)`` after every tick.

    ``values`` is a dict with ``y, x1, x2, u, r, dr, ddr, active, changed`` and
    ``estimates`` ``{observer: (xh1, xh2, th1, th2)}``. Raises
    :class:`~rosmotor.core.loop.DivergenceError` on a non-finite state, after
    the ticks before it. ``stop()`` returning True ends the run early (after a
    whole tick). The ticks are computed a block at a time (:func:`blocks`);
    :func:`trace` gives them as arrays, faster.
    """
    done = 0
    for tr in blocks(cfg, _BLOCK):
        for j in range(tr.ticks):
            on_tick(tr.start + j, _tick_values(tr, j))
            if stop is not None and stop():
                return tr.start + j + 1
        done = tr.start + tr.ticks
        if tr.error is not None:
            raise tr.error
    return done


def tick_doubles(v, observers):
    """
    The numbers of a tick's lockstep messages, in the order of
    :func:`rosmotor.wire.msgs.lockstep_layout`: y; x1, x2; each observer's
    xh1, xh2, th1, th2; u; r, dr.
    """
    doubles = [v['y'], v['x1'], v['x2']]
    est = v['estimates']
    for name in observers:
        doubles += est[name]
    doubles += (v['u'], v['r'], v['dr'])
    return doubles


def tick_messages(clock, k, v, observers):
    """
    The messages of tick k in canonical topic order: ``[(topic, bytes), ...]``.
    """
    s = clock.stamp(k)
    doubles = tick_doubles(v, observers)
    out, i = [], 0
    for topic, shape in msgs.lockstep_layout(observers, v['active']):
        if shape is None:
            out.append((topic, msgs.encode_clock(s)))
            continue
        parts = []
        for n in shape.n:
            parts.append(doubles[i:i + n])
            i += n
        out.append((topic, shape.encode(s, *parts)))
    if v['changed']:
        out.append(('/controller/active_observer', msgs.encode_string(v['active'])))
    return out


def run_to_bag(cfg, bag, progress=None, source='reference'):
    """
    Run the reference loop and record it to ``bag``; returns the number of ticks.
    """
    observers = cfg['controller']['observers']
    clock = Clock(cfg['sim_clock']['dt'], cfg['sim_clock']['duration'])
    run = {'source': source, 'observer': cfg['controller']['active_observer'],
           'ticks': clock.n, 'config': cfg}
    error, done = None, 0
    with BagWriter(bag, observers, run) as w:
        writers = {}
        for tr in blocks(cfg, _BLOCK):
            table = np.hstack([tr.values, tr.refs])[:, _tick_columns(tr.observers)]
            stamps = (tr.start + np.arange(tr.ticks, dtype=np.int64)) * clock.dt_ns
            # Runs of ticks with one active observer, each written at once (the same
            # bytes as tick_messages written message by message; tested).
            cuts = [0] + [j for j in np.flatnonzero(tr.changed).tolist() if j] + [tr.ticks]
            for a, b in zip(cuts[:-1], cuts[1:]):
                if a == b:
                    continue
                name = observers[int(tr.active[a])]
                if name not in writers:
                    writers[name] = w.ticks_writer(msgs.lockstep_layout(observers, name))
                write = writers[name]
                if write is None:
                    for j in range(a, b):
                        for topic, data in tick_messages(clock, tr.start + j,
                                                         _tick_values(tr, j), observers):
                            w.write(topic, int(stamps[j]), data)
                elif tr.changed[a]:
                    # The swap's String follows its tick's lockstep messages.
                    write(stamps[a:a + 1], table[a:a + 1])
                    w.write('/controller/active_observer', int(stamps[a]),
                            msgs.encode_string(name))
                    write(stamps[a + 1:b], table[a + 1:b])
                else:
                    write(stamps[a:b], table[a:b])
            done = tr.start + tr.ticks
            error = tr.error
            if progress is not None:
                progress(done, clock.n)
        if error is not None:
            raise error     # the bag closes marked failed, with every tick computed
    return done


def _tick_columns(observers):
    # Columns of Trace.values and .refs (as one table) in tick_doubles' order.
    n = len(observers)
    vals = [0, 1, 2] + [c for i in range(n) for c in range(4 + 4 * i, 8 + 4 * i)] + [3]
    return vals + [4 + 4 * n, 5 + 4 * n]


def _tick_values(tr, j):
    # The on_tick dict of the trace's row j (tick tr.start + j).
    row = tr.values[j].tolist()
    r = tr.refs[j].tolist()
    est = {name: tuple(row[4 + 4 * i:8 + 4 * i]) for i, name in enumerate(tr.observers)}
    return {'y': row[0], 'x1': row[1], 'x2': row[2], 'u': row[3], 'r': r[0], 'dr': r[1],
            'ddr': r[2], 'active': tr.observers[int(tr.active[j])],
            'changed': bool(tr.changed[j]), 'estimates': est}
