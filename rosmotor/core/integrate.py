"""
Integrators, kept apart from the models.

A model is ``f(t, x, u, params) -> dx`` with ``x`` and ``dx`` tuples of equal
length and ``u`` the tuple of inputs held over the step (zero-order hold). The
tuple elements may be floats or numpy arrays of one shape (a batch).
"""

_RK4 = {}


def _rk4_source(n):
    """
    Straight-line classic RK4 for states of length ``n`` (no per-element loops).
    """
    def names(prefix):
        return ['%s%d' % (prefix, i) for i in range(n)]

    def tup(items):
        return '(' + ', '.join(items) + (',)' if n == 1 else ')')

    def lhs(items):
        return ', '.join(items) + (',' if n == 1 else '')

    x, k1, k2, k3, k4 = names('x'), names('a'), names('b'), names('c'), names('d')
    stage = [(k1, 't', x, None), (k2, 't + h2', x, ('h2', k1)),
             (k3, 't + h2', x, ('h2', k2)), (k4, 't + h', x, ('h', k3))]
    src = ['def rk4_%d(f, t0, x, u, params, dt, substeps):' % n,
           '    h = dt / substeps',
           '    h2 = 0.5 * h',
           '    h6 = h / 6.0',
           '    %s = x' % lhs(x),
           '    for i in range(substeps):',
           '        t = t0 + i * h']
    for out, t, base, incr in stage:
        arg = tup(base) if incr is None else tup(
            '%s + %s * %s' % (xi, incr[0], ki) for xi, ki in zip(base, incr[1]))
        src.append('        %s = f(%s, %s, u, params)' % (lhs(out), t, arg))
    for i in range(n):
        src.append('        x{0} = x{0} + h6 * (a{0} + 2.0 * b{0} + 2.0 * c{0} + d{0})'.format(i))
    src.append('    return %s' % tup(x))
    return '\n'.join(src)


def _rk4_for(n):
    fn = _RK4.get(n)
    if fn is None:
        namespace = {}
        exec(compile(_rk4_source(n), '<rk4_%d>' % n, 'exec'), namespace)
        fn = _RK4[n] = namespace['rk4_%d' % n]
    return fn


def rk4(f, t0, x, u, params, dt, substeps):
    """
    Integrate ``f`` over [t0, t0 + dt] by ``substeps`` classic RK4 steps.

    Each step is ``x + h/6 (k1 + 2 k2 + 2 k3 + k4)`` with the stages evaluated
    at ``x + h/2 k1``, ``x + h/2 k2`` and ``x + h k3``. The loop body is
    generated once per state length as straight-line code (the hot path of
    every node), which gives the same floating-point operations as the
    textbook loop over components.

    Parameters
    ----------
    f : callable
        Model ``f(t, x, u, params)`` returning a tuple like ``x``.
    t0 : float
        Start of the interval.
    x : tuple
        State at ``t0``.
    u : tuple
        Inputs held constant over the interval.
    params : object
        Passed to ``f`` unchanged.
    dt : float
        Length of the interval.
    substeps : int
        Number of RK4 steps of length ``h = dt / substeps``.

    Returns
    -------
    tuple
        State at ``t0 + dt``.
    """
    return _rk4_for(len(x))(f, t0, tuple(x), u, params, dt, substeps)
