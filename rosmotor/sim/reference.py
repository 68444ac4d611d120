"""
The in-process reference loop (no ROS): SPEC section 3 exactly, recorded to a bag.

It writes the bag a graph run records, message for message; the graph's
integration tests compare against it.
"""
from rosmotor.config import ticks
from rosmotor.core.loop import Clock, Controller, Plant
from rosmotor.observers import registry
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagWriter


def simulate(cfg, on_tick, stop=None):
    """
    Run the closed loop of ``cfg``; call ``on_tick(k, values)`` after every tick.

    ``values`` is a dict with ``y, x1, x2, u, r, dr, ddr, active, changed`` and
    ``estimates`` ``{observer: (xh1, xh2, th1, th2)}``. Raises
    :class:`~rosmotor.core.loop.DivergenceError` on a non-finite state.
    ``stop()`` returning True ends the run early (after a whole tick).
    """
    observers = cfg['controller']['observers']
    n = ticks(cfg)
    plant = Plant(cfg['plant'])
    obs = [(name, registry.make(name, cfg[name])) for name in observers]
    ctl = Controller(cfg['controller'])
    u = y_prev = x2_prev = None
    for k in range(n):
        if k:
            plant.advance(u)
        y = plant.measure()
        x1, x2 = plant.x
        est = {}
        for name, o in obs:
            if k:
                o.advance(y_prev, u, x2_prev)
            est[name] = o.estimate(y)
        active, changed = ctl.select(k)
        ref = ctl.reference(k)
        u = ctl.torque(k, y, est[active], ref)
        on_tick(k, {'y': y, 'x1': x1, 'x2': x2, 'u': u, 'r': ref[0], 'dr': ref[1], 'ddr': ref[2],
                    'active': active, 'changed': changed or k == 0, 'estimates': est})
        y_prev, x2_prev = y, x2
        if stop is not None and stop():
            return k + 1
    return n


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
    with BagWriter(bag, observers, run) as w:
        write = w.write
        # The lockstep messages of a tick in one go (one layout per active observer);
        # the same bytes as tick_messages written message by message (tested).
        packed = {}

        def on_tick(k, v):
            s = clock.stamp(k)
            active = v['active']
            write_tick = packed.get(active, False)
            if write_tick is False:
                write_tick = packed[active] = w.tick_writer(
                    msgs.lockstep_layout(observers, active))
            if write_tick is None:
                for topic, data in tick_messages(clock, k, v, observers):
                    write(topic, s, data)
            else:
                write_tick(s, tick_doubles(v, observers))
                if v['changed']:
                    write('/controller/active_observer', s, msgs.encode_string(active))
            if progress is not None:
                progress(k + 1, clock.n)

        return simulate(cfg, on_tick)
