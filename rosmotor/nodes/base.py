"""
What every rosmotor node shares: parameters from the schema, lockstep QoS,
raw CDR publishing, and the Jazzy-style ``main()``.
"""
import argparse
import math
import sys

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult)
import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from rosmotor import config as config_mod
from rosmotor.core.loop import Clock as TickClock
from rosmotor.core.loop import DivergenceError
from rosmotor.nodes.env import die_with_parent_if_asked, ensure_localhost
from rosmotor.wire.bag import BagError

# Lockstep topics: reliable, and transient-local so that a node that joins late
# (start-up order is up to the OS) still receives every tick it missed.
LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
MSG_TYPES = {'sensor_msgs/msg/JointState': JointState, 'rosgraph_msgs/msg/Clock': Clock,
             'std_msgs/msg/String': String}
PROGRESS_TOPIC = '/recorder/progress'
# The launcher announces here a node process that ended during the run, so the
# graph stops waiting for it at once (DDS itself notices only after its lease).
NODE_EXIT_TOPIC = '/rosmotor/node_exit'
NODE_EXIT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=16,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Each launcher of a graph split across hosts reports here its host, its nodes and its
# state (rosmotor.graph.hosts); the recorder keeps who ran what.
LAUNCH_TOPIC = '/rosmotor/launch'
LAUNCH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=8,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)


_PTYPE = {'float': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
          'str': ParameterType.PARAMETER_STRING,
          'float[]': ParameterType.PARAMETER_DOUBLE_ARRAY,
          'str[]': ParameterType.PARAMETER_STRING_ARRAY}

_DEFAULTS = None


def _defaults():
    global _DEFAULTS
    if _DEFAULTS is None:
        _DEFAULTS = config_mod.load()
    return _DEFAULTS


def descriptor(node, name):
    """
    The ParameterDescriptor of ``node.name``, from the schema.
    """
    spec = config_mod.SCHEMA[node][name]
    # Only what the schema marks runtime may change during a run: a bag says how it was made.
    d = ParameterDescriptor(name=name, type=_PTYPE[spec.kind], description=spec.description,
                            read_only=not spec.runtime)
    d.additional_constraints = config_mod.rule_text(node, name)
    if spec.lo is not None and spec.kind == 'float':
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                     to_value=float(spec.hi), step=0.0)]
    elif spec.lo is not None and spec.kind == 'int':
        d.integer_range = [IntegerRange(from_value=_int64(math.ceil, spec.lo),
                                        to_value=_int64(math.floor, spec.hi), step=0)]
    return d


_INT64 = (-2 ** 63, 2 ** 63 - 1)


def _int64(rounding, bound):
    """
    A range bound as a ROS integer parameter's int64 (an open end becomes its limit).
    """
    if bound is None or not math.isfinite(bound):
        return _INT64[bound is None or bound > 0]
    return min(max(int(rounding(bound)), _INT64[0]), _INT64[1])


class RosmotorNode(Node):
    """
    A node whose parameters come from the rosmotor schema.

    ``self.cfg`` holds the validated values (``{name: value}``). A set of a
    runtime parameter is validated by the schema's rule in the on-set callback
    (a refusal carries the reason) and applied in the post-set callback.
    """

    # Set when any node of this process stops on an error (composed runs end then).
    failed = False
    # Why the first node of this process that diverged stopped (the recorder's bag says so).
    failure = None
    # {topic: callback} while a composed graph is built: what the nodes publish
    # on these topics is also handed to the callback directly (the recorder).
    local_sinks = None
    # Set by spin(): brings its loop back to Python (done flags, poll()).
    _wake = None
    _done = False

    @property
    def done(self):
        """
        True once the node has nothing left to do in this run.
        """
        return self._done

    @done.setter
    def done(self, value):
        self._done = value
        if value:
            self.wake()

    def wake(self):
        """
        Have the spin loop look at the done flags and call ``poll()`` soon.
        """
        if self._wake is not None:
            self._wake()

    def __init__(self, name, **kwargs):
        super().__init__(name, **kwargs)
        ensure_localhost()
        self.kind = name if name in config_mod.SCHEMA else kwargs.get('kind', name)
        defaults = _defaults()[self.kind]
        self._check_overrides()
        self.cfg = {}
        for pname in config_mod.SCHEMA[self.kind]:
            try:
                p = self.declare_parameter(pname, defaults[pname], descriptor(self.kind, pname))
            except (InvalidParameterTypeException, InvalidParameterValueException) as e:
                raise config_mod.ConfigError('%s.%s: %s' % (self.kind, pname, ' '.join(
                    str(e).split())))
            self.cfg[pname] = config_mod.coerce(self.kind, pname, p.value)
        for pname, value in self.cfg.items():
            err = config_mod.check_value(self.kind, pname, value)
            if err:
                raise config_mod.ConfigError('%s.%s = %r: %s' % (self.kind, pname, value, err))
        err = config_mod.check_node(self.kind, self.cfg)
        if err:
            raise config_mod.ConfigError(err)
        self.clock_ticks = TickClock(self.cfg.get('dt', defaults.get('dt', 1e-3)),
                                     self.cfg.get('duration', 1.0))
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._apply)
        self.done = False
        self.exit_code = 0

    def _check_overrides(self):
        """
        Refuse a value from ``--params-file`` or ``-p`` by the schema's rule, as the launcher does.

        rclpy would otherwise refuse it first, by the descriptor's range, with an exception.
        """
        # rclpy has no public view of the overrides it took from the command line and the
        # parameters file before they are declared: the private dict is the one place
        # (test_style checks that the pinned rclpy still sets it).
        given = getattr(self, '_parameter_overrides', {})
        for pname in config_mod.SCHEMA[self.kind]:
            if pname in given:
                v = config_mod.coerce(self.kind, pname, given[pname].value)
                err = config_mod.check_value(self.kind, pname, v)
                if err:
                    raise config_mod.ConfigError('%s.%s = %r: %s' % (self.kind, pname, v, err))

    def _validate(self, params):
        values = dict(self.cfg)
        for p in params:
            if p.name not in config_mod.SCHEMA[self.kind]:
                continue
            try:
                v = config_mod.coerce(self.kind, p.name, p.value)
            except config_mod.ConfigError as e:
                return SetParametersResult(successful=False, reason=str(e))
            err = config_mod.check_value(self.kind, p.name, v)
            if err:
                return SetParametersResult(successful=False,
                                           reason='%s.%s = %r: %s' % (self.kind, p.name, v, err))
            values[p.name] = v
        err = config_mod.check_node(self.kind, values)
        if err:
            return SetParametersResult(successful=False, reason=err)
        return SetParametersResult(successful=True)

    def _apply(self, params):
        for p in params:
            if p.name in config_mod.SCHEMA[self.kind]:
                self.cfg[p.name] = config_mod.coerce(self.kind, p.name, p.value)
                self.on_parameter(p.name, self.cfg[p.name])

    def poll(self):
        """
        Called by the spin loop between callbacks (override for timed work).
        """

    def on_parameter(self, name, value):
        """
        A runtime parameter changed (override where one is allowed).
        """

    def raw_pub(self, topic, msgtype, qos=LOCKSTEP_QOS):
        """
        A publisher of raw CDR bytes on ``topic``.

        While a composed graph is built with a sink for ``topic``
        (:attr:`local_sinks`), every message published is also handed to
        that sink, in this process, after it is published.
        """
        pub = self.create_publisher(MSG_TYPES[msgtype], topic, qos)
        sinks = RosmotorNode.local_sinks
        sink = sinks.get(topic) if sinks else None
        return pub if sink is None else _Tee(pub, sink)

    def raw_sub(self, topic, msgtype, callback, qos=LOCKSTEP_QOS):
        """
        A subscription handing ``callback`` the raw CDR bytes of each message.
        """
        return self.create_subscription(MSG_TYPES[msgtype], topic, callback, qos, raw=True)

    def on_node_exit(self, callback):
        """
        Call ``callback(name)`` when the launcher reports that node ``name`` ended.
        """
        def receive(data):
            from rosmotor.wire.msgs import decode_string
            callback(decode_string(data))
        self.raw_sub(NODE_EXIT_TOPIC, 'std_msgs/msg/String', receive, NODE_EXIT_QOS)

    def diverged(self, err):
        """
        Report a non-finite state (tick and variable) and stop this node.
        """
        why = err.describe(self.clock_ticks.dt)
        self.get_logger().error('%s; stopping' % why)
        self.exit_code = 3
        self.done = True
        RosmotorNode.failed = True
        if RosmotorNode.failure is None:
            RosmotorNode.failure = why

    def close(self):
        """
        Release resources at exit (override).
        """


def _help(name, doc, argv):
    p = argparse.ArgumentParser(prog=name, description=doc, epilog=(
        'Parameters come from a ROS 2 parameters file: '
        '%s --ros-args --params-file config/paper.yaml' % name))
    p.parse_args(argv)


def run_node(factory, name, doc, args=None):
    """
    Jazzy-style main: init, spin until done or shutdown, destroy, try_shutdown.

    Returns the process exit code.
    """
    argv = sys.argv if args is None else args
    from rclpy.utilities import remove_ros_args
    _help(name, doc, remove_ros_args(argv)[1:])
    ensure_localhost()
    die_with_parent_if_asked()
    rclpy.init(args=argv)
    node = None
    code = 0
    try:
        node = factory()
        spin([node])
        code = node.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except config_mod.ConfigError as e:
        print('%s: configuration error: %s' % (name, e), file=sys.stderr)
        code = 2
    except DivergenceError as e:
        print('%s: %s' % (name, e), file=sys.stderr)
        code = 3
    except (BagError, OSError) as e:
        print('%s: %s' % (name, e), file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


class _Tee:
    """
    A publisher that also hands each message to a sink in the same process.
    """

    def __init__(self, pub, sink):
        self._pub = pub

        def publish(data):
            pub.publish(data)
            sink(data)
        self.publish = publish

    def __getattr__(self, name):
        return getattr(self._pub, name)


#: Longest stay of the event loop in C++ between two looks at the done flags and polls.
POLL_S = 0.5


def spin(nodes, until=None, executor=None):
    """
    Spin ``nodes`` on one EventsExecutor until ``until()`` (default: all done).

    The callbacks drive the graph while the event loop stays in C++
    (``spin_until_future_complete``); it comes back to Python when a node
    is done or asks for it (:meth:`RosmotorNode.wake`), and at least every
    :data:`POLL_S` seconds, so the done flags and the nodes' ``poll()`` are
    always seen (never stopped by raising from a callback). A node's
    ``poll()`` may return the seconds until it wants to be polled again.
    """
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    ex = executor or EventsExecutor()
    if until is None:
        def until():
            return all(n.done for n in nodes)
    pending = [None]

    def wake():
        f = pending[0]
        if f is not None and not f.done():
            f.set_result(None)
    for n in nodes:
        n._wake = wake
        ex.add_node(n)
    # Only nodes with timed work are polled; the rest act in their callbacks.
    pollers = [n for n in nodes if type(n).poll is not RosmotorNode.poll]
    try:
        while not until() and rclpy.ok(context=nodes[0].context):
            # Polling computes its own timeout: a wake from poll() itself is not needed.
            pending[0] = None
            timeout = POLL_S
            for n in pollers:
                if not n.done:
                    due = n.poll()
                    if due is not None:
                        timeout = max(0.0, min(timeout, due))
            if until():
                break
            pending[0] = future = Future()
            ex.spin_until_future_complete(future, timeout_sec=timeout)
    finally:
        pending[0] = None
        for n in nodes:
            n._wake = None
            ex.remove_node(n)
