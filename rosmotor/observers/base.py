"""
The observer interface: what a plugin declares, and its step, written once.

A subclass of :class:`Observer` declares its parameters, its states and what it
needs each tick, and gives SPEC section 3, step 2 as two plain functions over
floats (``math``), which numba compiles where it can:

- ``advance_state(x, p, t0, y_prev, u_prev, x2_prev, dt, substeps)`` integrates
  the state array ``x`` in place over [t0, t0 + dt] with y_{k-1}, u_{k-1} and the
  true x2(t_{k-1}) held (:func:`rosmotor.core.integrate.rk4_of` gives RK4);
- ``output(k, x, p, y, est)`` writes ``(xh1, xh2, th1, th2)`` at t_k into
  ``est``, after its output map or measurement update with y_k (a filter
  updates ``x`` in place).

``p`` is what :meth:`Observer.params` returns (a NamedTuple of floats) and the
state at tick 0 what :meth:`Observer.initial` returns. The same two functions
serve the node, the reference loop, batches and replay: compiled by numba, or
in Python with one line that says why. rosmotor checks the state and the
estimate after each call; a non-finite value stops the run with one line that
names the observer, the tick and the variable.

Everything else (the parameter schema and YAML section, the node and its
topics, the controller's choices, the metrics and the report labels) is
derived from these declarations.
"""
import math
from typing import Any, Callable, ClassVar, Dict, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from rosmotor.core.loop import check_finite, compiled, DivergenceError, ESTIMATE
from rosmotor.core.loop import observer_step_of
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

    def check(self, value: Any) -> Optional[str]:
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
    advance_state, output : staticmethod
        Its step, as the module docstring says.
    needs_true_state : bool
        Whether ``advance_state`` needs the true x2(t_{k-1}); :meth:`uses_true_state`
        may decide it from the configuration instead.
    order : int
        Where it comes in listings (rosmotor's own first).
    colour : str, optional
        Its colour in figures.

    Methods to implement: :meth:`params` and :meth:`initial`. The constructor
    takes the node configuration: ``{name: value}`` with its parameters and
    ``dt``, ``substeps``, ``vartheta``.
    """

    label: ClassVar[Optional[str]] = None
    parameters: ClassVar[Dict[str, ObserverParam]] = {}
    states: ClassVar[Tuple[str, ...]] = ()
    advance_state: ClassVar[Optional[Callable[..., None]]] = None
    output: ClassVar[Optional[Callable[..., None]]] = None
    needs_true_state: ClassVar[bool] = False
    order: ClassVar[int] = 100
    #: Colour in figures (None: one of a palette).
    colour: ClassVar[Optional[str]] = None
    #: Whether ``rosmotor paper`` runs it (rosmotor's own observers).
    paper: ClassVar[bool] = False
    #: Set by the registry: the node name (entry-point name).
    name: ClassVar[Optional[str]] = None

    def __init__(self, c: Dict[str, Any]):
        self.c = c
        self.dt, self.substeps = float(c['dt']), int(c['substeps'])
        self.needs_state = self.uses_true_state(c)
        self.p = self.params(c)
        self.state = np.array(self.initial(c), dtype=float)
        if len(self.state) != len(self.states):
            raise ObserverError('observer %s: initial() gives %d values for %d states'
                                % (self.name, len(self.state), len(self.states)))
        self.est = np.zeros(4)
        self._step: Any = None

    def params(self, c: Dict[str, Any]) -> Any:
        """
        The parameters ``p`` its functions take (a NamedTuple or tuple of floats).
        """
        raise NotImplementedError

    def initial(self, c: Dict[str, Any]) -> Sequence[float]:
        """
        Its state at tick 0 (before y_0), one float per name of :attr:`states`.
        """
        raise NotImplementedError

    @classmethod
    def uses_true_state(cls, c: Dict[str, Any]) -> bool:
        """
        Whether this configuration needs the true x2(t_{k-1}) each tick.
        """
        return cls.needs_true_state

    @classmethod
    def step_function(cls) -> Callable[..., int]:
        """
        Its step (:func:`rosmotor.core.loop.observer_step_of` of its two functions).
        """
        advance, output = cls.advance_state, cls.output
        if advance is None or output is None:
            raise ObserverError('observer %s declares no advance_state and output functions'
                                % cls.name)
        return observer_step_of(advance, output)

    def compiled_step(self) -> Any:
        """
        The step as called from Python: compiled once per observer class.

        Its calls pass arrays and parameters of this observer's own types (the
        state, the estimate, :meth:`params`), so numba need not type them each tick.
        """
        if self._step is None:
            self._step = compiled(self.step_function(), 'observer %s' % self.name, self.p,
                                  fixed_types=True)
        return self._step

    @property
    def x(self) -> Tuple[float, ...]:
        """
        The state after the last tick (a filter's posterior).
        """
        return tuple(self.state.tolist())

    def _call(self, k: int, y_prev: float, u_prev: float, x2_prev: Optional[float], y: float,
              do_advance: bool, do_output: bool) -> None:
        step = self._step or self.compiled_step()
        args = (k, self.state, self.p, float(y_prev), float(u_prev),
                0.0 if x2_prev is None else float(x2_prev), float(y), self.dt, self.substeps,
                self.est, do_advance, do_output)
        if step.is_compiled:
            code = step(*args)
        else:
            with np.errstate(all='ignore'):     # in Python, a divergence is named, not warned of
                code = step(*args)
        if code >= 0:
            raise self.divergence(k, code)

    def divergence(self, k: int, code: int) -> DivergenceError:
        """
        The error for the step's ``code`` at tick k, naming the first non-finite value.
        """
        names, values = (ESTIMATE, self.est) if code == 2 else (self.states, self.state)
        node = self.name or type(self).__name__     # unregistered: its class
        try:
            check_finite(node, k, names, values.tolist(), self.dt)
        except DivergenceError as e:
            return e
        return DivergenceError(node, k, names[0], float('nan'), self.dt)

    def tick(self, k: int, y_prev: float, u_prev: float, x2_prev: Optional[float],
             y: float) -> Tuple[float, float, float, float]:
        """
        Tick k in one call of the step: advance (k > 0), then the estimate with y_k.

        Returns ``(xh1, xh2, th1, th2)`` at t_k.
        """
        self._call(k, y_prev, u_prev, x2_prev, y, True, True)
        e = self.est.tolist()
        return e[0], e[1], e[2], e[3]
