"""
Parameters of running nodes: ``rosmotor param set`` (what ``ros2 param set`` does) and
``rosmotor param list --live``, with rclpy's AsyncParameterClient.
"""
import contextlib
import os
import sys
import time

import yaml

from rosmotor.errors import RosmotorError
from rosmotor.graph import domains


class ParamError(RosmotorError):
    """
    The parameter could not be set; the message says why.
    """


def _domain():
    if 'ROS_DOMAIN_ID' in os.environ:
        return None
    runs = domains.active_runs()
    if len(runs) == 1:
        return runs[0][1]
    if not runs:
        raise ParamError('no running rosmotor launch found on this machine '
                         '(set ROS_DOMAIN_ID to reach another graph)')
    raise ParamError('several rosmotor launches are running (%s): set ROS_DOMAIN_ID to '
                     'choose one' % ', '.join('domain %d: %s' % (d, b) for _, d, b, _ in runs))


class _Session:
    """
    An rclpy node of its own in the running graph's domain, to ask other nodes.
    """

    def __init__(self, n, ex, timeout):
        self.node, self.ex, self.timeout = n, ex, timeout

    def client(self, node):
        """
        A parameter client of ``node`` once its services show, else None.
        """
        from rclpy.parameter_client import AsyncParameterClient
        client = AsyncParameterClient(self.node, node)
        return client if client.wait_for_services(timeout_sec=self.timeout) else None

    def answer(self, future):
        """
        The result of ``future``, or None if it did not come within the timeout.
        """
        self.ex.spin_until_future_complete(future, timeout_sec=self.timeout)
        return future.result() if future.done() else None


@contextlib.contextmanager
def _session(timeout):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    domain = _domain()
    domains.ensure_localhost()
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    n = ex = None
    try:
        n = rclpy.create_node('rosmotor_param_%d' % os.getpid(), context=context)
        ex = SingleThreadedExecutor(context=context)
        ex.add_node(n)
        yield _Session(n, ex, timeout)
    finally:
        if ex is not None:
            ex.shutdown()
        if n is not None:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


def _remote(node):
    return node if node.startswith('/') else '/' + node


def set_parameter(node, name, value, timeout=10.0):
    """
    Set ``name`` of the running ``node``; returns 0, or 1 with the node's reason.
    """
    from rclpy.parameter import Parameter
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError:
        parsed = value
    if parsed is None:
        parsed = value
    try:
        param = Parameter(name, value=parsed)
    except (TypeError, ValueError) as e:
        print('rosmotor param: value %r: %s' % (value, e), file=sys.stderr)
        return 1
    remote = _remote(node)
    try:
        with _session(timeout) as s:
            client = s.client(remote)
            if client is None:
                raise ParamError('node %s not found (no parameter service within %.0f s)'
                                 % (remote, timeout))
            answer = s.answer(client.set_parameters([param]))
            if answer is None:
                raise ParamError('%s did not answer within %.0f s' % (remote, timeout))
            result = answer.results[0]
            if not result.successful and 'undeclared' in (result.reason or ''):
                names = s.answer(client.list_parameters())
                known = sorted(names.result.names) if names is not None else []
                raise ParamError('%s has no parameter %s (its parameters: %s)'
                                 % (remote, name, ', '.join(known) or 'none listed'))
            if not result.successful:
                raise ParamError('%s refused %s = %s: %s'
                                 % (remote, name, value, result.reason or 'no reason given'))
    except ParamError as e:
        print('rosmotor param: %s' % e, file=sys.stderr)
        return 1
    print('set %s %s = %s' % (remote, name, value))
    return 0


#: ParameterType -> the kind names of the schema.
_KIND = {1: 'bool', 2: 'int', 3: 'float', 4: 'str', 5: 'bytes[]', 6: 'bool[]', 7: 'int[]',
         8: 'float[]', 9: 'str[]'}


def _allowed(d):
    if d.additional_constraints:
        return d.additional_constraints
    for r in list(d.floating_point_range) + list(d.integer_range):
        return 'from %g to %g' % (r.from_value, r.to_value)
    return ''


def _graph_nodes(s, names):
    """
    Which of ``names`` run in the graph, in that order.

    Discovery takes a while on a loaded machine, node by node: once the controller
    shows, wait for the plant, the clock and every observer it runs, then for the
    set to stop growing for a moment (the recorder and the live view are optional).
    """
    deadline = time.monotonic() + s.timeout

    def seen():
        s.ex.spin_once(timeout_sec=0.1)
        return {n for n, ns in s.node.get_node_names_and_namespaces() if ns == '/'}
    now = seen()
    while 'controller' not in now and time.monotonic() < deadline:
        now = seen()
    if 'controller' in now:
        need = ({'plant', 'sim_clock'} | set(_observers_run(s))) & set(names)
        while not need <= now and time.monotonic() < deadline:
            now = seen()
        quiet = time.monotonic() + 1.0
        while time.monotonic() < min(quiet, deadline):
            more = seen()
            if more != now:
                now, quiet = more, time.monotonic() + 1.0
    return [n for n in names if n in now]


def _observers_run(s):
    # The controller's observers parameter: the observer nodes of the graph ([] if unread).
    client = s.client('/controller')
    if client is None:
        return []
    got = s.answer(client.get_parameters(['observers']))
    if got is None or not got.values:
        return []
    return [str(v) for v in got.values[0].string_array_value]


def live_parameters(nodes, timeout=10.0, known=()):
    """
    ``[(node, name, kind, value, allowed, change, description), ...]`` of running nodes.

    ``nodes`` names them (None: every node of ``known`` that runs in the graph).

    Raises
    ------
    ParamError
        If no graph runs, a node is not found or does not answer.
    """
    from rclpy.parameter import parameter_value_to_python
    rows = []
    with _session(timeout) as s:
        if nodes is None:
            nodes = _graph_nodes(s, known)
            if not nodes:
                raise ParamError('no rosmotor node found in the running graph within %.0f s'
                                 % timeout)
        for node in nodes:
            remote = _remote(node)
            client = s.client(remote)
            if client is None:
                raise ParamError('node %s not found (no parameter service within %.0f s)'
                                 % (remote, timeout))
            listed = s.answer(client.list_parameters())
            names = sorted(listed.result.names) if listed is not None else None
            descs = s.answer(client.describe_parameters(names)) if names else None
            values = s.answer(client.get_parameters(names)) if names else None
            if descs is None or values is None:
                raise ParamError('%s did not answer within %.0f s' % (remote, timeout))
            for d, v in zip(descs.descriptors, values.values):
                rows.append((remote.lstrip('/'), d.name, _KIND.get(d.type, '?'),
                             parameter_value_to_python(v), _allowed(d),
                             'read-only' if d.read_only else 'runtime', d.description))
    return rows
