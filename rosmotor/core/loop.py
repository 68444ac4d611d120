"""
The sampled-data closed loop of SPEC section 3, one component per node.

Each class holds one node's state and advances it exactly as the SPEC says; the
ROS nodes and the in-process reference loop both drive these classes, so the
graph and the reference compute the same numbers with the same code. The
observers are plugins (:mod:`rosmotor.observers`) with the same two calls.
"""
import math

from rosmotor.core import reference as reference_mod
from rosmotor.core.integrate import stepper
from rosmotor.core.models import control, ControlParams, plant_f, PlantParams
from rosmotor.core.noise import Noise
from rosmotor.errors import RosmotorError

_NS = 1000000000


class DivergenceError(RosmotorError):
    """
    A state became non-finite: names the node, the tick (and its time) and the variable.
    """

    exit_code = 3

    def __init__(self, node, tick, variable, value, dt=None):
        super().__init__(node, tick, variable, value)
        self.node, self.tick, self.variable, self.value = node, tick, variable, value
        self.dt = dt

    def describe(self, dt=None):
        """
        Human-readable message with the simulated time of the tick.
        """
        dt = self.dt if dt is None else dt
        when = '' if dt is None else ' (t = %.6g s)' % (self.tick * dt)
        return '%s diverged at tick %d%s: %s = %r' % (
            self.node, self.tick, when, self.variable, self.value)

    def __str__(self):
        return self.describe()


def check_finite(node, tick, names, values, dt=None):
    """
    Raise :class:`DivergenceError` naming the first non-finite value of ``values``.
    """
    # One C-level test for the usual case: a sum is finite only if every term is
    # (a finite sum that overflows falls through to the search below, which finds none).
    if math.isfinite(sum(values)):
        return
    for n, v in zip(names, values):
        if not math.isfinite(v):
            raise DivergenceError(node, tick, n, v, dt)


class Clock:
    """
    Tick arithmetic: t_k = k*dt, stamps in integer nanoseconds.
    """

    def __init__(self, dt, duration):
        self.dt = dt
        self.dt_ns = int(round(dt * _NS))
        self.n = int(round(duration / dt))

    def stamp(self, k):
        """
        Header stamp [ns] of tick k.
        """
        return k * self.dt_ns

    def tick(self, stamp_ns):
        """
        Tick index of a stamp (stamps are whole multiples of dt).
        """
        return stamp_ns // self.dt_ns

    def time(self, k):
        """
        t_k = k*dt, the time the models see.
        """
        return k * self.dt


class Plant:
    """
    The plant: RK4 over each control period with u held, then y_k = x1 + n_k.
    """

    NAMES = ('x1', 'x2')

    def __init__(self, c):
        self.p = PlantParams(c['theta1'], c['theta2'], c['vartheta'])
        self.dt, self.substeps = c['dt'], c['substeps']
        self.x = (c['x1_0'], c['x2_0'])
        self.noise = Noise(c['noise_model'], c['noise'], c['seed'])
        self.k = 0
        self._step = stepper(plant_f, self.p, self.dt, self.substeps, 2, 1)

    def advance(self, u_prev):
        """
        Integrate from t_{k} to t_{k+1} with the held torque; returns the new tick.
        """
        self.x = self._step(self.k * self.dt, self.x, (u_prev,))
        self.k += 1
        check_finite('plant', self.k, self.NAMES, self.x, self.dt)
        return self.k

    def measure(self):
        """
        y_k (consumes the tick's noise draw); call once per tick.
        """
        y = self.noise.sample(self.x[0])
        check_finite('plant', self.k, ('y',), (y,), self.dt)
        return y


class Controller:
    """
    Certainty-equivalent controller with a reference profile and observer swaps.

    A swap (scheduled or requested) takes effect at the next tick computed.
    """

    def __init__(self, c, schedule=None):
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
        self.p = ControlParams(c['alpha1'], c['alpha2'], c['vartheta'])
        self.dt = c['dt']
        self.observers = tuple(c['observers'])
        self.active = c['active_observer']
        self.pending = None
        self.schedule = [(float(t), str(name)) for t, name in schedule]
        self.profile = reference_mod.make(c['reference'], c['reference_value'],
                                          c['sines_amplitudes'], c['sines_frequencies'])

    def request(self, observer):
        """
        Ask for ``observer`` from the next tick on.
        """
        self.pending = observer

    def _due(self, k):
        t = k * self.dt
        n = 0
        while n < len(self.schedule) and self.schedule[n][0] <= t + 1e-12:
            n += 1
        return n

    def peek(self, k):
        """
        The observer tick k would use, without committing to it.
        """
        if self.pending is not None:
            return self.pending
        n = self._due(k)
        return self.schedule[n - 1][1] if n else self.active

    def select(self, k):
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

    def reference(self, k):
        """
        ``(r, dr, ddr)`` at t_k.
        """
        return self.profile(k * self.dt)

    def torque(self, k, y, est, ref):
        """
        u_k from y_k, the active observer's estimate ``(xh1, xh2, th1, th2)`` and the reference.
        """
        u = control(y, est[1], est[2], est[3], ref[0], ref[1], ref[2], self.p)
        check_finite('controller', k, ('u',), (u,), self.dt)
        return u
