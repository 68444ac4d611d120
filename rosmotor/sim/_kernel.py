"""
The compiled whole run: the reference loop's ticks in one numba function.

Private: :mod:`rosmotor.sim.reference` is its one user. The loop is
generated per set of components from their own model functions (the plant's,
each observer's :class:`~rosmotor.observers.base.KernelModel`, the noise's
measurement, the control law): their RK4s and output maps are the nodes'
compiled code (:mod:`rosmotor.core.integrate`), called in the order of SPEC
section 3 with the same inputs, so a tick computes the floats of the Python
loop bit for bit (tested). The source is cached with numba's machine code, so
only the first run of a set of components compiles.
"""
import numpy as np

from rosmotor.core import integrate
from rosmotor.core.loop import check_finite, DivergenceError
from rosmotor.core.models import control, plant_f
from rosmotor.core.noise import MEASUREMENT
from rosmotor.observers.base import ESTIMATE

_BUILT = {}


class _Unavailable(Exception):
    pass


def _component(prefix, source, parts):
    # The run function's argument names for one compiled part, and where their
    # values come from: (source, attribute) with source 'plant', 'controller'
    # or an observer's index.
    names, ops, lines = parts
    return ['%s_%d' % (prefix, i) for i in range(len(names))], \
        [(source, a) for a in names], ops, lines


def _source(models, noise_model):
    """
    ``(source, getters)`` of the run function for these observer models.
    """
    ops, functions, values = [], [], []
    pa, pv, o, lines = _component('pp', 'plant', integrate.jit_parts(plant_f, 2, 1, 'rk4_plant'))
    ops += o
    functions.append(lines)
    values += pv
    m_names, m_ops, m_lines = integrate.jit_function_parts(
        MEASUREMENT[noise_model], (0, 0, 0), 'measure')
    if m_names:
        raise _Unavailable('the measurement reads parameters')
    ops += m_ops
    functions.append(m_lines)
    obs = []
    for i, (x0, km) in enumerate(models):
        n, m = len(x0), len(km.inputs)
        nf = n if km.integrated is None else km.integrated
        flags = integrate.flags_of(km.f, nf, m, km.params)
        parts = [('f', integrate.jit_parts(km.f, nf, m, 'rk4_o%d' % i, flags)),
                 ('g', integrate.jit_function_parts(km.output, (n, 0, None), 'out_o%d' % i))]
        if km.predict is not None:
            parts.append(('h', integrate.jit_function_parts(km.predict, (n, None),
                                                            'pred_o%d' % i)))
        if km.update is not None:
            parts.append(('w', integrate.jit_function_parts(km.update, (n, 0, None),
                                                            'upd_o%d' % i)))
        names = {}
        for tag, part in parts:
            a, v, o, lines = _component('%s%d' % (tag, i), i, part)
            ops += o
            functions.append(lines)
            values += v
            names[tag] = a
        obs.append((n, nf, km.inputs, names))
    ca, cv, o, lines = _component('cp', 'controller', integrate.jit_function_parts(
        control, (0,) * 7 + (None,), 'control_law'))
    ops += o
    functions.append(lines)
    values += cv

    held = {'y': 'y_prev', 'u': 'u', 'x2': 'x2_prev'}
    nobs = len(obs)
    states = ['xp'] + ['xo%d' % i for i in range(nobs)] + ['u', 'y_prev', 'x2_prev']
    args = ['k0', 'k1', 'dt', 'substeps'] + states
    args += ['a', 'draws', 'r', 'dr', 'ddr', 'active', 'out', 'bad']
    args += pa + [v for *_, names in obs for tag in 'fghw' for v in names.get(tag, ())] + ca

    def check(vec, width, code, ind):
        # Non-finite: the values go to ``bad`` and the run ends at this tick.
        elems = ['%s[%d]' % (vec, j) for j in range(width)] if width else [vec]
        test = ' and '.join('math.isfinite(%s)' % e for e in elems)
        body = ['%sif not (%s):' % (ind, test)]
        body += ['%s    bad[%d] = %s' % (ind, j, e) for j, e in enumerate(elems)]
        body.append('%s    return (k, %d, %s)' % (ind, code, ', '.join(states)))
        return body

    # Ticks k0 .. k1 - 1, from the states (and held inputs) left by tick k0 - 1;
    # the arrays hold the block's ticks, row j = k - k0.
    b = ['def run(%s):' % ', '.join(args),
         '    for k in range(k0, k1):',
         '        j = k - k0',
         '        if k:',
         '            t0 = (k - 1) * dt',
         '            xp = rk4_plant(t0, xp, (u,), %sdt, substeps)'
         % ''.join(v + ', ' for v in pa)]
    b += check('xp', 2, 0, '            ')
    b += ['        y = measure(xp[0], draws[j], a)']
    b += check('y', 0, 1, '        ')
    b += ['        x1 = xp[0]', '        x2 = xp[1]',
          '        out[j, 0] = y', '        out[j, 1] = x1', '        out[j, 2] = x2']
    for i, (n, nf, inputs, names) in enumerate(obs):
        u_in = '(%s,)' % ', '.join(held[v] for v in inputs)
        xs = ['xo%d[%d]' % (i, j) for j in range(n)]
        step = 'rk4_o{0}(t0, ({1},), {2}, {3}dt, substeps)'.format(
            i, ', '.join(xs[:nf]), u_in, ''.join(v + ', ' for v in names['f']))
        b += ['        if k:']
        if 'h' in names:
            # The other states from the state at the period's start, then the integrated ones.
            b += ['            rest%d = pred_o%d(%s)' % (i, i, ', '.join(xs + names['h'])),
                  '            xo%d = %s + rest%d' % (i, step, i)]
        else:
            b += ['            xo%d = %s' % (i, step)]
        b += check('xo%d' % i, n, 2 + 3 * i, '            ')
        if 'w' in names:
            b += ['        xo%d = upd_o%d(%s)' % (i, i, ', '.join(xs + ['y'] + names['w']))]
            b += check('xo%d' % i, n, 3 + 3 * i, '        ')
        b += ['        e%d = out_o%d(%s)' % (i, i, ', '.join(xs + ['y'] + names['g']))]
        b += check('e%d' % i, 4, 4 + 3 * i, '        ')
        b += ['        out[j, %d] = e%d[%d]' % (4 + 4 * i + c, i, c) for c in range(4)]
    b += ['        act = active[j]', '        e = e0']
    for i in range(1, nobs):
        b += ['        if act == %d:' % i, '            e = e%d' % i]
    b += ['        u = control_law(y, e[1], e[2], e[3], r[j], dr[j], ddr[j], %s)'
          % ', '.join(ca)]
    b += check('u', 0, 2 + 3 * nobs, '        ')
    b += ['        out[j, 3] = u', '        y_prev = y', '        x2_prev = x2',
          '    return (k1, -1, %s)' % ', '.join(states)]
    functions.append(b)
    src = integrate.jit_module('The whole run of plant, %d observer(s) and controller' % nobs,
                               ops, functions)
    return src, values


def _built(models, noise_model):
    # (compiled run, getters), once per set of component models.
    key = (noise_model,) + tuple(
        (km.f, km.output, km.predict, km.update, km.inputs, len(x0), km.integrated,
         type(km.params), integrate.flags_of(km.f, len(x0) if km.integrated is None
                                             else km.integrated, len(km.inputs), km.params))
        for x0, km in models)
    if key not in _BUILT:
        try:
            src, getters = _source(models, noise_model)
            _BUILT[key] = integrate.load_jit(src, 'run').run, getters, key
        except (_Unavailable, ValueError, OSError):
            _BUILT[key] = None
    return _BUILT[key]


class Run:
    """
    A compiled run of given components, advanced a block of ticks at a time.

    Made by :func:`start`; :meth:`step` carries the states (and the held
    inputs) from one block to the next, so consecutive blocks compute what
    one block would.
    """

    def __init__(self, plant, observers, ctl, models, built):
        self.plant, self.observers = plant, observers
        self.models = models
        self.fn, getters, self.key = built
        params = {'plant': plant.p, 'controller': ctl.p}
        params.update((i, km.params) for i, (_, km) in enumerate(models))
        self.values = [getattr(params[src], attr) for src, attr in getters]
        self.carry = None
        self.bad = np.zeros(max([2, 4] + [len(x0) for x0, _ in models]))

    def step(self, k0, k1, active, refs):
        """
        Ticks ``k0 .. k1 - 1`` (following the previous block); None if numba refuses.

        Parameters
        ----------
        k0, k1 : int
            The block's ticks.
        active : numpy.ndarray
            Index (into the observers) of the active observer at each of them.
        refs : tuple of numpy.ndarray
            ``r, dr, ddr`` at each of them.

        Returns
        -------
        tuple or None
            ``(out, ticks, error)``: ``out`` a ``(k1 - k0, 4 + 4 * observers)``
            array of y, x1, x2, u and each observer's estimate per tick, valid
            for its first ``ticks`` rows, and the
            :class:`~rosmotor.core.loop.DivergenceError` that ended the run,
            or None. None (the noise of the block drawn) when numba cannot
            compile the run.
        """
        plant, m = self.plant, k1 - k0
        draws = plant.noise.draws(m)
        if self.carry is None:
            models = self.models
            if m and k0 == 0 and any(km.start is not None for _, km in models):
                # y_0 by the measurement the loop compiles: the same floats.
                y0 = MEASUREMENT[plant.noise.model](plant.x[0], float(draws[0]),
                                                    plant.noise.amplitude)
                models = [(x0 if km.start is None else km.start(x0, y0), km)
                          for x0, km in models]
            self.carry = ((tuple(float(v) for v in plant.x),)
                          + tuple(tuple(float(v) for v in x0) for x0, _ in models)
                          + (0.0, 0.0, 0.0))
        out = np.full((m, 4 + 4 * len(self.models)), np.nan)
        try:
            k, code, *carry = self.fn(
                k0, k1, float(plant.dt), int(plant.substeps), *self.carry,
                plant.noise.amplitude, draws, refs[0], refs[1], refs[2],
                np.ascontiguousarray(active, dtype=np.int64), out, self.bad, *self.values)
        except integrate.jit_errors():
            _BUILT[self.key] = None   # numba cannot compile it: the Python loop from now on
            return None
        self.carry = tuple(carry)
        if code < 0:
            return out, m, None
        out[k - k0:] = np.nan
        return out, k - k0, self._error(k, code)

    def _error(self, k, code):
        # The DivergenceError of the Python path for the kernel's code at tick k.
        if code == 0:
            node, names = 'plant', self.plant.NAMES
        elif code == 1:
            node, names = 'plant', ('y',)
        elif code == 2 + 3 * len(self.models):
            node, names = 'controller', ('u',)
        else:
            name, o = self.observers[(code - 2) // 3]
            node, names = name, (ESTIMATE if (code - 2) % 3 == 2 else o.states)
        try:
            check_finite(node, k, names, tuple(self.bad[:len(names)].tolist()), self.plant.dt)
        except DivergenceError as e:     # the Python path's error, returned
            return e
        raise RuntimeError('compiled run ended at tick %d without a non-finite value' % k)


def start(plant, observers, ctl):
    """
    The compiled run of these components at tick 0, or None without a compiled form.

    Parameters
    ----------
    plant : rosmotor.core.loop.Plant
        At tick 0 (its state, noise and parameters are read; its noise is drawn).
    observers : list of (name, Observer)
        At tick 0.
    ctl : rosmotor.core.loop.Controller
        Its parameters.

    Returns
    -------
    Run or None
    """
    if not integrate.jit_enabled():
        return None
    models = []
    for _, o in observers:
        km = o.kernel_model()
        if km is None or getattr(km.params, 'ops', None) is not integrate.SCALAR:
            return None
        models.append((o.x, km))
    built = _built(models, plant.noise.model)
    if built is None:
        return None
    return Run(plant, observers, ctl, models, built)
