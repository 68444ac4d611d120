"""
The observer interface: what a plugin declares and the two calls of a control period.

A subclass of :class:`Observer` declares its parameters, its states and what it
needs each tick, and implements SPEC section 3, step 2:

- ``advance(y_prev, u_prev, x2_prev)`` integrates its state over
  [t_{k-1}, t_k] with y_{k-1}, u_{k-1} (and, if it needs it, the true
  x2(t_{k-1})) held;
- ``estimate(y)`` returns ``(xh1, xh2, th1, th2)`` at t_k, after its output
  map or measurement update with y_k. It is called exactly once per tick.

Everything else (the parameter schema and YAML section, the node and its
topics, the controller's choices, the batch, the metrics and the report
labels) is derived from these declarations.
"""
import math
from typing import Any, NamedTuple, Optional, Tuple

from rosmotor.errors import RosmotorError


class ObserverError(RosmotorError, ValueError):
    """
    An observer plugin is unknown or unusable; the message names it.
    """


class ObserverParam(NamedTuple):
    """
    One parameter of an observer.

    Attributes
    ----------
    kind : str
        ``float``, ``int``, ``str`` or ``float[]``.
    default : object
        Its value unless the configuration sets one.
    description : str
        What it means (the ROS parameter descriptor shows it).
    lo, hi : float, optional
        Allowed range (of every element, for ``float[]``), inclusive.
    strict : bool
        The lower bound itself is excluded (a gain that must be > 0).
    length : int, optional
        Number of elements of a ``float[]``.
    choices : tuple of str, optional
        Allowed values of a ``str``.
    runtime : bool
        May change while the graph runs (else it is read-only for a run).
    """

    kind: str
    default: Any
    description: str
    lo: Optional[float] = None
    hi: Optional[float] = None
    strict: bool = False
    length: Optional[int] = None
    choices: Optional[Tuple[str, ...]] = None
    runtime: bool = False

    def check(self, value):
        """
        None if ``value`` (already of the right kind) obeys the declaration, else the rule.
        """
        if self.kind == 'str':
            if self.choices and value not in self.choices:
                return 'must be one of: %s' % ', '.join(self.choices)
            return None
        values = value if self.kind == 'float[]' else [value]
        if self.length is not None and len(values) != self.length:
            return 'must be a list of %d numbers' % self.length
        lo = -math.inf if self.lo is None else self.lo
        hi = math.inf if self.hi is None else self.hi
        for v in values:
            ok = math.isfinite(v) and (v > lo if self.strict else v >= lo) and v <= hi
            if not ok:
                rule = 'a finite number'
                if self.lo is not None:
                    rule += ' %s %g' % ('>' if self.strict else '>=', self.lo)
                if self.hi is not None:
                    rule += ' <= %g' % self.hi
                return ('every element must be ' if self.kind == 'float[]' else 'must be ') + rule
        return None


#: The names of an estimate's four values.
ESTIMATE = ('xh1', 'xh2', 'th1', 'th2')


class KernelModel(NamedTuple):
    """
    An observer as plain model functions, for the compiled whole-run loop.

    The loop integrates ``f`` by the nodes' RK4 and evaluates ``output``, both
    compiled from their own source (:mod:`rosmotor.core.integrate`), so it
    computes what ``advance`` and ``estimate`` compute, bit for bit; an
    observer that declares none runs on the Python loop.

    Attributes
    ----------
    f : callable
        The model ``f(t, x, u, params)``, straight-line code (the form of
        :mod:`rosmotor.core.models`), over the observer's state ``x``.
    params : object
        Its parameters (scalar ops), read once.
    inputs : tuple of str
        The held inputs ``f`` takes, in order, each ``'y'``, ``'u'`` or ``'x2'``
        (y_{k-1}, u_{k-1}, the true x2(t_{k-1})).
    output : callable
        ``output(x, y, params) -> (xh1, xh2, th1, th2)``, straight-line code:
        what ``estimate(y)`` returns.
    integrated : int, optional
        How many leading states ``f`` integrates (None: all of them).
    predict : callable, optional
        ``predict(x, params)``: the other states at the end of the control
        period, from the state at its start (a filter's covariance).
    update : callable, optional
        ``update(x, y, params) -> x``: the measurement update with y_k, before
        ``output`` (a filter's posterior); the state keeps it.
    start : callable, optional
        ``start(x, y) -> x`` in Python: the state at tick 0 once y_0 is known.
    """

    f: Any
    params: Any
    inputs: Tuple[str, ...]
    output: Any
    integrated: Optional[int] = None
    predict: Any = None
    update: Any = None
    start: Any = None


class Observer:
    """
    Base class of every observer plugin.

    Class attributes to declare
    ---------------------------
    label : str
        Short name for reports and figures ("I&I", "SM", "EKF").
    parameters : dict
        ``{name: ObserverParam}``. Every observer also gets ``dt``, ``substeps``
        and ``vartheta``, shared by the whole graph.
    states : tuple of str
        Names of its state variables (divergence messages name them).
    needs_true_state : bool
        Whether ``advance`` needs the true x2(t_{k-1}); :meth:`uses_true_state`
        may decide it from the configuration instead.
    order : int
        Where it comes in listings (rosmotor's own first).
    colour : str, optional
        Its colour in figures.

    The constructor takes the node configuration: ``{name: value}`` with its
    parameters and ``dt``, ``substeps``, ``vartheta``.
    """

    label = None
    parameters = {}
    states = ()
    needs_true_state = False
    order = 100
    #: Colour in figures (None: one of a palette).
    colour = None
    #: Whether ``rosmotor paper`` runs it (rosmotor's own observers).
    paper = False
    #: Set by the registry: the node name (entry-point name).
    name = None

    def __init__(self, c):
        self.c = c
        self.dt, self.substeps = c['dt'], c['substeps']
        self.k = 0
        self.needs_state = self.uses_true_state(c)

    @classmethod
    def uses_true_state(cls, c):
        """
        Whether this configuration needs the true x2(t_{k-1}) each tick.
        """
        return cls.needs_true_state

    @classmethod
    def array_model(cls, cfgs):
        """
        The observer over numpy arrays for a batch of configurations, or None.

        An observer that returns None is still swept, one run at a time.
        """
        return None

    def kernel_model(self):
        """
        This observer as a :class:`KernelModel` (its state is ``self.x``), or None.

        With None, runs that include it take the Python loop (slower, same numbers).
        """
        return None

    def advance(self, y_prev, u_prev, x2_prev=None):
        """
        Integrate over [t_{k-1}, t_k] with the held inputs; returns the new tick.
        """
        raise NotImplementedError

    def estimate(self, y):
        """
        ``(xh1, xh2, th1, th2)`` at the current tick, from the measurement y_k.
        """
        raise NotImplementedError


class ArrayModel(NamedTuple):
    """
    An observer as an ODE over numpy arrays, for the vectorised batch.

    Attributes
    ----------
    f : callable
        The model ``f(t, x, u, params)`` (the same function the scalar observer uses).
    x0 : list of numpy.ndarray
        Initial state, one array (one element per run) per state.
    params : callable
        ``params(idx)``: the model's parameters for the runs ``idx`` (None: all),
        evaluated with :data:`rosmotor.core.ops.ARRAY`.
    inputs : callable
        ``inputs(y, u, x2)``: the tuple of held inputs ``f`` takes.
    output : callable
        ``output(x, y, params)``: ``(xh1, xh2, th1, th2)`` from the state rows and y_k.
    """

    f: Any
    x0: Any
    params: Any
    inputs: Any
    output: Any


def per_run(cfgs, node, name, index=None):
    """
    ``node.name`` of every configuration: a float if all agree, else an array (one per run).
    """
    import numpy as np
    vals = [c[node][name] if index is None else c[node][name][index] for c in cfgs]
    if all(v == vals[0] for v in vals):
        return float(vals[0])
    return np.array(vals, dtype=float)
