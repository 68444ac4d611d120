"""
The sampled-data closed loop of SPEC section 3: each component's step, and the tick.

Each component's step is one plain function: :func:`plant_step`, an observer's
step made by :func:`observer_step_of` from the observer's two functions, and
the control law :func:`rosmotor.core.models.control`. :func:`tick_of` is the
tick of SPEC section 3 for a set of components, the steps called in order;
:func:`run_of` runs it over a block of ticks. The reference loop runs that
compiled, each node calls its own component's step compiled (the same
function), so the graph and the reference compute the same numbers with the
same code. A step reports a non-finite value by a code, and the caller names it
(:class:`DivergenceError`).
"""
import math
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import numpy as np

from rosmotor.core import profiles
from rosmotor.core.integrate import rk4_of
from rosmotor.core.jit import Compiled, distinct, jitable, jitable_inline, type_of
from rosmotor.core.models import control, ControlParams, plant_f, PlantParams
from rosmotor.core.noise import measure, Noise
from rosmotor.errors import RosmotorError

_NS = 1000000000
#: The names of an estimate's four values.
ESTIMATE = ('xh1', 'xh2', 'th1', 'th2')


class DivergenceError(RosmotorError):
    """
    A state became non-finite: names the node, the tick (and its time) and the variable.
    """

    exit_code = 3

    def __init__(self, node: str, tick: int, variable: str, value: float,
                 dt: Optional[float] = None):
        super().__init__(node, tick, variable, value)
        self.node, self.tick, self.variable, self.value = node, tick, variable, value
        self.dt = dt

    def describe(self, dt: Optional[float] = None) -> str:
        """
        Human-readable message with the simulated time of the tick.
        """
        dt = self.dt if dt is None else dt
        when = '' if dt is None else ' (t = %.6g s)' % (self.tick * dt)
        return '%s diverged at tick %d%s: %s = %r' % (
            self.node, self.tick, when, self.variable, self.value)

    def __str__(self) -> str:
        return self.describe()


def check_finite(node: str, tick: int, names: Sequence[str], values: Sequence[float],
                 dt: Optional[float] = None) -> None:
    """
    Raise :class:`DivergenceError` naming the first non-finite value of ``values``.
    """
    # One C-level test for the usual case: a sum is finite only if every term is
    # (a finite sum that overflows falls through to the search below, which finds none).
    if math.isfinite(sum(values)):
        return
    for n, v in zip(names, values):
        if not math.isfinite(v):
            raise DivergenceError(node, tick, n, float(v), dt)


class Clock:
    """
    Tick arithmetic: t_k = k*dt, stamps in integer nanoseconds.
    """

    def __init__(self, dt: float, duration: float):
        self.dt = dt
        self.dt_ns = int(round(dt * _NS))
        self.n = int(round(duration / dt))

    def stamp(self, k: int) -> int:
        """
        Header stamp [ns] of tick k.
        """
        return k * self.dt_ns

    def tick(self, stamp_ns: int) -> int:
        """
        Tick index of a stamp (stamps are whole multiples of dt).
        """
        return stamp_ns // self.dt_ns

    def time(self, k: int) -> float:
        """
        t_k = k*dt, the time the models see.
        """
        return k * self.dt


# -- the component steps -----------------------------------------------------


@jitable
def finite(v: Any) -> bool:
    """
    Whether every element of ``v`` is finite.
    """
    for i in range(len(v)):
        if not math.isfinite(v[i]):
            return False
    return True


_plant_rk4 = rk4_of(plant_f)


@jitable
def plant_step(k: int, x: Any, p: PlantParams, u_prev: float, draw: float, a: float,
               kind: int, dt: float, substeps: int) -> Tuple[int, float]:
    """
    The plant at tick k: x over [t_{k-1}, t_k] with u_{k-1} held (k > 0), then y_k.

    Returns ``(code, y)``: code -1, or 0 for a non-finite state, 1 for a
    non-finite y. ``draw`` is the tick's noise draw, ``a`` its amplitude,
    ``kind`` the noise model (:func:`rosmotor.core.noise.measure`).
    """
    if k:
        _plant_rk4((k - 1) * dt, x, (u_prev,), p, dt, substeps)
        if not finite(x):
            return 0, math.nan
    y = measure(kind, x[0], draw, a)
    if not math.isfinite(y):
        return 1, y
    return -1, y


_OBSERVER_STEPS: Dict[Tuple[Callable, Callable], Callable] = {}


def observer_step_of(advance: Callable, output: Callable) -> Callable:
    """
    An observer's step at tick k from its two functions (see :mod:`rosmotor.observers.base`).

    ``step(k, x, p, y_prev, u_prev, x2_prev, y, dt, substeps, est, do_advance,
    do_output)``: with ``do_advance`` and k > 0, ``advance`` integrates the
    state ``x`` over [t_{k-1}, t_k] with the held inputs; with ``do_output``,
    ``output`` writes the estimate at t_k into ``est`` (and may update ``x``).
    Returns -1, or 0 for a non-finite state after ``advance``, 1 after
    ``output``, 2 for a non-finite estimate.
    """
    key = (advance, output)
    if key in _OBSERVER_STEPS:
        return _OBSERVER_STEPS[key]
    jitable(advance)
    jitable(output)

    @jitable_inline
    def step(k: int, x: Any, p: Any, y_prev: float, u_prev: float, x2_prev: float, y: float,
             dt: float, substeps: int, est: Any, do_advance: bool, do_output: bool) -> int:
        if do_advance and k:
            advance(x, p, (k - 1) * dt, y_prev, u_prev, x2_prev, dt, substeps)
            if not finite(x):
                return 0
        if do_output:
            output(k, x, p, y, est)
            if not finite(x):
                return 1
            if not finite(est):
                return 2
        return -1

    _OBSERVER_STEPS[key] = step
    return step


# -- the tick of a set of components, and a block of ticks -------------------


def _observers_of(steps: Sequence[Callable], i: int = 0) -> Callable:
    # Observers i, i+1, ... at tick k, each by its own step: a chain of closures, one
    # per observer, so that compiled code calls each step directly (inlined into the
    # tick: each link's call passed every array field by field). ``ps`` is the
    # parameters as a nested pair (p_i, (p_i+1, ...)): they differ in type.
    if i == len(steps):
        @jitable_inline
        def none(k: int, xs: Any, ps: Any, ests: Any, y_prev: float, u_prev: float,
                 x2_prev: float, y: float, dt: float, substeps: int) -> int:
            return -1
        return none
    step, rest = steps[i], _observers_of(steps, i + 1)

    @jitable_inline
    def observers(k: int, xs: Any, ps: Any, ests: Any, y_prev: float, u_prev: float,
                  x2_prev: float, y: float, dt: float, substeps: int) -> int:
        code = step(k, xs[i], ps[0], y_prev, u_prev, x2_prev, y, dt, substeps, ests[i],
                    True, True)
        if code >= 0:
            return 3 * i + code
        return rest(k, xs, ps[1], ests, y_prev, u_prev, x2_prev, y, dt, substeps)
    return observers


def tick_of(steps: Sequence[Callable], plant: Callable = plant_step,
            law: Callable = control) -> Callable:
    """
    The tick of SPEC section 3 for the plant, observers with these steps, and the controller.

    ``plant`` and ``law`` are the plant's step and the control law (their
    compiled forms where the tick itself runs in Python but the components
    compile).

    ``tick(k, xp, pp, draw, a, kind, xs, ps, ests, held, act, r, dr, ddr, cp,
    dt, substeps, row)``: the plant (state ``xp``, parameters ``pp``), each
    observer i (state ``xs[i]``, parameters the i-th of the nested pairs ``ps``,
    estimate into the array ``ests[i]``) and the control law with the estimate of
    observer ``act``. ``held`` holds u_{k-1}, y_{k-1}, x2(t_{k-1}) and is moved
    on to tick k. ``row`` receives y, x1, x2, u and each observer's estimate.
    Returns -1, or the code of the first non-finite value: 0, 1 the plant's
    (state, y), 2 + 3i + c observer i's (its step's code c), 2 + 3n the torque.
    """
    observers = _observers_of(tuple(steps))
    n = len(steps)

    @jitable
    def tick(k: int, xp: Any, pp: PlantParams, draw: float, a: float, kind: int, xs: Any,
             ps: Any, ests: Any, held: Any, act: int, r: float, dr: float, ddr: float,
             cp: ControlParams, dt: float, substeps: int, row: Any) -> int:
        code, y = plant(k, xp, pp, held[0], draw, a, kind, dt, substeps)
        row[0] = y
        if code >= 0:
            return code
        row[1] = xp[0]
        row[2] = xp[1]
        code = observers(k, xs, ps, ests, held[1], held[0], held[2], y, dt, substeps)
        if code >= 0:
            return 2 + code
        e = ests[act]
        u = law(y, e[1], e[2], e[3], r, dr, ddr, cp)
        row[3] = u
        if not math.isfinite(u):
            return 2 + 3 * n
        for i in range(n):
            for c in range(4):
                row[4 + 4 * i + c] = ests[i][c]
        held[0] = u
        held[1] = y
        held[2] = xp[1]
        return -1
    return tick


def run_of(steps: Sequence[Callable], plant: Callable = plant_step,
           law: Callable = control) -> Callable:
    """
    ``run(k0, k1, ...)``: the ticks k0 .. k1 - 1 of :func:`tick_of` ``(steps, plant, law)``.

    Its arguments are the tick's, with ``draws``, ``active``, ``r``, ``dr``,
    ``ddr`` arrays over the block and ``out`` its rows. Returns ``(k, code)``:
    the tick it stopped at (k1 at the end) and the code of the non-finite value.
    """
    tick = tick_of(steps, plant, law)

    def run(k0: int, k1: int, xp: Any, pp: PlantParams, draws: Any, a: float, kind: int,
            xs: Any, ps: Any, ests: Any, held: Any, active: Any, r: Any, dr: Any, ddr: Any,
            cp: ControlParams, dt: float, substeps: int, out: Any) -> Tuple[int, int]:
        for k in range(k0, k1):
            j = k - k0
            code = tick(k, xp, pp, draws[j], a, kind, xs, ps, ests, held, active[j], r[j],
                        dr[j], ddr[j], cp, dt, substeps, out[j])
            if code >= 0:
                return k, code
        return k1, -1
    return distinct(run, tick)


# -- the components as objects (the nodes' shells and the reference loop) ----

_COMPILED: Dict[Any, Compiled] = {}


def compiled(fn: Callable, what: str, *extra: Any, fixed_types: bool = False) -> Compiled:
    """
    The :class:`~rosmotor.core.jit.Compiled` form of ``fn``, one per function and parameter type.

    ``fixed_types``: every call passes the argument types of the first (a node's
    step), which spares numba's typing of them on each call.
    """
    key = (fn, fixed_types) + tuple(type_of(e) for e in extra)
    if key not in _COMPILED:
        _COMPILED[key] = Compiled(fn, what, extra, fixed_types=fixed_types)
    return _COMPILED[key]


class Plant:
    """
    The plant: RK4 over each control period with u held, then y_k = x1 + n_k.
    """

    NAMES = ('x1', 'x2')

    def __init__(self, c: Dict[str, Any]):
        self.p = PlantParams(float(c['theta1']), float(c['theta2']), float(c['vartheta']))
        self.dt, self.substeps = float(c['dt']), int(c['substeps'])
        self.state = np.array([c['x1_0'], c['x2_0']], dtype=float)
        self.noise = Noise(c['noise_model'], c['noise'], c['seed'])
        self.k = 0
        self._step = compiled(plant_step, 'the plant', self.p, fixed_types=True)

    @property
    def x(self) -> Tuple[float, ...]:
        """
        ``(x1, x2)`` at the current tick.
        """
        return tuple(self.state.tolist())

    def _run(self, k: int, u_prev: float, draw: float, a: float) -> float:
        code, y = self._step(k, self.state, self.p, float(u_prev), draw, a, self.noise.kind,
                             self.dt, self.substeps)
        if code == 0:
            check_finite('plant', k, self.NAMES, self.x, self.dt)
        if code == 1:
            check_finite('plant', k, ('y',), (y,), self.dt)
        return y

    def step(self, k: int, u_prev: float) -> float:
        """
        Tick k (integrated from tick k - 1 with u_{k-1} held, for k > 0) and its y_k.

        One call of the compiled step (the reference loop's); consumes the tick's draw.
        """
        y = self._run(k, u_prev, self.noise.draw(), self.noise.amplitude)
        self.k = k
        return y


class Controller:
    """
    Certainty-equivalent controller with a reference profile and observer swaps.

    A swap (scheduled or requested) takes effect at the next tick computed.
    """

    def __init__(self, c: Dict[str, Any],
                 schedule: Optional[Sequence[Tuple[float, str]]] = None):
        """
        ``c``: the controller's configuration; ``schedule``: its ``swap_schedule``
        parsed, ``[(t, observer), ...]`` (rosmotor.config.parse_schedule), which
        may be left out only when the configuration schedules no swap.
        """
        if schedule is None:
            if c['swap_schedule']:
                raise ValueError('controller.swap_schedule %r: pass it parsed as the schedule'
                                 % c['swap_schedule'])
            schedule = ()
        self.p = ControlParams(float(c['alpha1']), float(c['alpha2']), float(c['vartheta']))
        self.dt = c['dt']
        self.observers = tuple(c['observers'])
        self.active = c['active_observer']
        self.pending: Optional[str] = None
        self.schedule = [(float(t), str(name)) for t, name in schedule]
        self.profile = profiles.make(c['reference'], c['reference_value'],
                                     c['sines_amplitudes'], c['sines_frequencies'])
        # In Python: a call of the compiled law costs as much (about 1.3 us), and the
        # controller's process then never loads numba (about 120 MB of memory).
        self._law = control

    def request(self, observer: str) -> None:
        """
        Ask for ``observer`` from the next tick on.
        """
        self.pending = observer

    def _due(self, k: int) -> int:
        t = k * self.dt
        n = 0
        while n < len(self.schedule) and self.schedule[n][0] <= t + 1e-12:
            n += 1
        return n

    def peek(self, k: int) -> str:
        """
        The observer tick k would use, without committing to it.
        """
        if self.pending is not None:
            return self.pending
        n = self._due(k)
        return self.schedule[n - 1][1] if n else self.active

    def select(self, k: int) -> Tuple[str, bool]:
        """
        The observer used at tick k (applies due swaps); returns (name, changed).
        """
        if self.pending is None and not self.schedule:
            return self.active, False   # the usual tick: nothing to apply
        new = self.peek(k)
        del self.schedule[:self._due(k)]
        self.pending = None
        changed = new != self.active
        self.active = new
        return new, changed

    def reference(self, k: int) -> Tuple[float, float, float]:
        """
        ``(r, dr, ddr)`` at t_k.
        """
        return self.profile(k * self.dt)

    def torque(self, k: int, y: float, est: Sequence[float],
               ref: Sequence[float]) -> float:
        """
        u_k from y_k, the active observer's estimate ``(xh1, xh2, th1, th2)`` and the reference.
        """
        u = self._law(float(y), float(est[1]), float(est[2]), float(est[3]), float(ref[0]),
                      float(ref[1]), float(ref[2]), self.p)
        check_finite('controller', k, ('u',), (u,), self.dt)
        return u


def _control_each(x1: Any, x2: Any, theta1: float, theta2: float, r: Any, dr: Any, ddr: Any,
                  p: ControlParams, out: Any) -> None:
    for i in range(len(out)):
        out[i] = control(x1[i], x2[i], theta1, theta2, r[i], dr[i], ddr[i], p)


def control_over(x1: Any, x2: Any, theta1: float, theta2: float, r: Any, dr: Any, ddr: Any,
                 p: ControlParams) -> Any:
    """
    The control law at every element of the arrays (u*: the true states and parameters).
    """
    out = np.empty(len(x1))
    arrays = [np.ascontiguousarray(v, dtype=float) for v in (x1, x2, r, dr, ddr)]
    compiled(_control_each, 'the control law over arrays', p)(
        arrays[0], arrays[1], float(theta1), float(theta2), arrays[2], arrays[3], arrays[4],
        p, out)
    return out
