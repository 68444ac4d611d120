"""
The in-process reference loop (no ROS): SPEC section 3 exactly, recorded to a bag.

It writes the bag a graph run records, message for message; the graph's
integration tests compare against it.
"""
from typing import Any, NamedTuple, Tuple

import numpy as np

from rosmotor.config import ticks
from rosmotor.core import reference as reference_mod
from rosmotor.core.loop import Clock, Controller, DivergenceError, Plant
from rosmotor.observers import registry
from rosmotor.sim import _kernel
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagWriter

#: Ticks written to a bag at a time (between progress reports).
_BLOCK = 8192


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
    """

    observers: Tuple[str, ...]
    ticks: int
    values: Any
    refs: Any
    active: Any
    changed: Any
    error: Any

    def estimate(self, name):
        """
        ``(ticks, 4)`` array of one observer's estimates.
        """
        i = 4 + 4 * self.observers.index(name)
        return self.values[:, i:i + 4]


def _components(cfg):
    plant = Plant(cfg['plant'])
    obs = [(name, registry.make(name, cfg[name])) for name in cfg['controller']['observers']]
    return plant, obs, Controller(cfg['controller'])


def _selections(ctl, n, observers):
    # The observer the controller uses at each tick, and the ticks where it changes.
    active = np.empty(n, dtype=np.int64)
    changed = np.zeros(n, dtype=bool)
    if n:
        changed[0] = True
    if ctl.pending is None and not ctl.schedule:
        active[:] = observers.index(ctl.active)
        return active, changed
    for k in range(n):
        name, ch = ctl.select(k)
        active[k] = observers.index(name)
        changed[k] |= ch
    return active, changed


def trace(cfg):
    """
    Run the closed loop of ``cfg`` (SPEC section 3) and return every tick.

    The whole run is compiled when every component has a compiled form (the
    observers' :meth:`~rosmotor.observers.base.Observer.kernel_model`, numba
    installed); otherwise the components step tick by tick in Python. Both
    compute the same floats as the nodes.

    Returns
    -------
    Trace
        The ticks; a divergence ends it early and is kept in ``error``.
    """
    observers = tuple(cfg['controller']['observers'])
    n = ticks(cfg)
    plant, obs, ctl = _components(cfg)
    active, changed = _selections(ctl, n, observers)
    refs = np.empty((n, 3))
    refs[:, 0], refs[:, 1], refs[:, 2] = reference_mod.evaluate(ctl.profile, np.arange(n) * ctl.dt)
    fast = _kernel.run(plant, obs, ctl, n, active, (refs[:, 0], refs[:, 1], refs[:, 2]))
    if fast is None:
        # Fresh components: a compiled attempt that failed may have drawn the noise.
        plant, obs, _ = _components(cfg)
        values, done, error = _python_run(plant, obs, ctl, n, active, refs)
    else:
        values, done, error = fast
    return Trace(observers, done, values[:done], refs[:done], active[:done], changed[:done],
                 error)


def _python_run(plant, obs, ctl, n, active, refs):
    # The components tick by tick (an observer without a compiled form).
    rows = []
    refs = refs.tolist()
    active = active.tolist()
    u = y_prev = x2_prev = None
    error = None
    try:
        for k in range(n):
            if k:
                plant.advance(u)
            y = plant.measure()
            x1, x2 = plant.x
            row = [y, x1, x2, 0.0]
            est = []
            for name, o in obs:
                if k:
                    o.advance(y_prev, u, x2_prev)
                est.append(o.estimate(y))
                row += est[-1]
            u = ctl.torque(k, y, est[active[k]], refs[k])
            row[3] = u
            rows.append(row)
            y_prev, x2_prev = y, x2
    except DivergenceError as e:
        error = e
    values = np.full((n, 4 + 4 * len(obs)), np.nan)
    if rows:
        values[:len(rows)] = rows
    return values, len(rows), error


def simulate(cfg, on_tick, stop=None):
    """
    Run the closed loop of ``cfg``; call ``on_tick(k, values)`` after every tick.

    ``values`` is a dict with ``y, x1, x2, u, r, dr, ddr, active, changed`` and
    ``estimates`` ``{observer: (xh1, xh2, th1, th2)}``. Raises
    :class:`~rosmotor.core.loop.DivergenceError` on a non-finite state, after
    the ticks before it. ``stop()`` returning True ends the calls early (after a
    whole tick; the run itself is computed first, by :func:`trace`, which gives
    the same ticks as arrays, faster).
    """
    tr = trace(cfg)
    for k in range(tr.ticks):
        on_tick(k, _tick_values(tr, k))
        if stop is not None and stop():
            return k + 1
    if tr.error is not None:
        raise tr.error
    return tr.ticks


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
    tr = trace(cfg)
    with BagWriter(bag, observers, run) as w:
        table = np.hstack([tr.values, tr.refs])[:, _tick_columns(tr.observers)]
        stamps = np.arange(tr.ticks, dtype=np.int64) * clock.dt_ns
        # Runs of ticks with one active observer, written a block at a time (the
        # same bytes as tick_messages written message by message; tested).
        starts = np.flatnonzero(tr.changed).tolist() + [tr.ticks]
        writers = {}
        for a, b in zip(starts[:-1], starts[1:]):
            name = observers[int(tr.active[a])]
            if name not in writers:
                writers[name] = w.ticks_writer(msgs.lockstep_layout(observers, name))
            block = writers[name]
            for lo in range(a, b, _BLOCK):
                hi = min(b, lo + _BLOCK)
                if block is None:
                    for k in range(lo, hi):
                        for topic, data in tick_messages(clock, k, _tick_values(tr, k),
                                                         observers):
                            w.write(topic, int(stamps[k]), data)
                elif lo == a:
                    # The swap's String follows its tick's lockstep messages.
                    block(stamps[a:a + 1], table[a:a + 1])
                    w.write('/controller/active_observer', int(stamps[a]),
                            msgs.encode_string(name))
                    block(stamps[a + 1:hi], table[a + 1:hi])
                else:
                    block(stamps[lo:hi], table[lo:hi])
                if progress is not None:
                    progress(hi, clock.n)
    if tr.error is not None:
        raise tr.error
    return tr.ticks


def _tick_columns(observers):
    # Columns of Trace.values and .refs (as one table) in tick_doubles' order.
    n = len(observers)
    vals = [0, 1, 2] + [c for i in range(n) for c in range(4 + 4 * i, 8 + 4 * i)] + [3]
    return vals + [4 + 4 * n, 5 + 4 * n]


def _tick_values(tr, k):
    # The on_tick dict of tick k.
    row = tr.values[k].tolist()
    r = tr.refs[k].tolist()
    est = {name: tuple(row[4 + 4 * i:8 + 4 * i]) for i, name in enumerate(tr.observers)}
    return {'y': row[0], 'x1': row[1], 'x2': row[2], 'u': row[3], 'r': r[0], 'dr': r[1],
            'ddr': r[2], 'active': tr.observers[int(tr.active[k])],
            'changed': bool(tr.changed[k]), 'estimates': est}
