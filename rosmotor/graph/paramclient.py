"""
``rosmotor param set``: what ``ros2 param set`` does, with rclpy's AsyncParameterClient.
"""
import os
import sys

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


def set_parameter(node, name, value, timeout=10.0):
    """
    Set ``name`` of the running ``node``; returns 0, or 1 with the node's reason.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    try:
        domain = _domain()
    except ParamError as e:
        print('rosmotor param: %s' % e, file=sys.stderr)
        return 1
    domains.ensure_localhost()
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
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        n = rclpy.create_node('rosmotor_param_%d' % os.getpid(), context=context)
        from rclpy.executors import SingleThreadedExecutor
        ex = SingleThreadedExecutor(context=context)
        ex.add_node(n)
        remote = node if node.startswith('/') else '/' + node
        client = AsyncParameterClient(n, remote)
        if not client.wait_for_services(timeout_sec=timeout):
            print('rosmotor param: node %s not found (no parameter service within %.0f s)'
                  % (remote, timeout), file=sys.stderr)
            return 1
        future = client.set_parameters([param])
        ex.spin_until_future_complete(future, timeout_sec=timeout)
        if not future.done():
            print('rosmotor param: %s did not answer within %.0f s' % (remote, timeout),
                  file=sys.stderr)
            return 1
        result = future.result().results[0]
        if not result.successful and 'undeclared' in (result.reason or ''):
            names = client.list_parameters()
            ex.spin_until_future_complete(names, timeout_sec=timeout)
            known = sorted(names.result().result.names) if names.done() else []
            print('rosmotor param: %s has no parameter %s (its parameters: %s)'
                  % (remote, name, ', '.join(known) or 'none listed'), file=sys.stderr)
            return 1
        if not result.successful:
            print('rosmotor param: %s refused %s = %s: %s'
                  % (remote, name, value, result.reason or 'no reason given'), file=sys.stderr)
            return 1
        print('set %s %s = %s' % (remote, name, value))
        return 0
    finally:
        ex.shutdown()
        n.destroy_node()
        rclpy.try_shutdown(context=context)
