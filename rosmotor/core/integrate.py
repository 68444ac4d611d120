"""
Integrators, kept apart from the models.

A model is ``f(t, x, u, params) -> dx`` with ``x`` and ``dx`` tuples of equal
length and ``u`` the tuple of inputs held over the step (zero-order hold). The
tuple elements may be floats or numpy arrays of one shape (a batch).
"""


def rk4(f, t0, x, u, params, dt, substeps):
    """
    Integrate ``f`` over [t0, t0 + dt] by ``substeps`` classic RK4 steps.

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
    h = dt / substeps
    h2 = 0.5 * h
    h6 = h / 6.0
    for i in range(substeps):
        t = t0 + i * h
        k1 = f(t, x, u, params)
        k2 = f(t + h2, tuple([a + h2 * b for a, b in zip(x, k1)]), u, params)
        k3 = f(t + h2, tuple([a + h2 * b for a, b in zip(x, k2)]), u, params)
        k4 = f(t + h, tuple([a + h * b for a, b in zip(x, k3)]), u, params)
        x = tuple([a + h6 * (b + 2.0 * c + 2.0 * d + e)
                   for a, b, c, d, e in zip(x, k1, k2, k3, k4)])
    return x
