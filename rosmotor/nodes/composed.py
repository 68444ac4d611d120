"""
All rosmotor nodes in one process on one EventsExecutor (ROS 2 composition).

Each node reads the same parameters file as in the multi-process graph, so the
bag is the same; only the transport stays in one process.
"""
import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.utilities import remove_ros_args

from rosmotor import config as config_mod
from rosmotor.errors import RosmotorError
from rosmotor.nodes.base import RosmotorNode, spin
from rosmotor.nodes.env import die_with_parent_if_asked, ensure_localhost
from rosmotor.wire.bag import BagError


def build(observers, cli_args, with_recorder=True, live=None, only=None):
    """
    Create the graph's nodes (recorder first, clock last).

    The recorder is fed by the other nodes directly (their publishers hand it
    each message they publish) instead of by its subscriptions; the bag is the
    same. A live view (:class:`rosmotor.nodes.live.LiveView`) is handed each
    message after the recorder. With ``only`` (node names), just those nodes are
    built, the rest of the graph runs elsewhere, and the recorder, if built,
    hears every topic through its subscriptions.
    """
    from rosmotor.nodes.controller import ControllerNode
    from rosmotor.nodes.observer import ObserverNode
    from rosmotor.nodes.plant import PlantNode
    from rosmotor.nodes.recorder import RecorderNode
    from rosmotor.nodes.sim_clock import SimClockNode

    def wanted(name):
        return only is None or name in only
    with_recorder = with_recorder and wanted('recorder')
    whole = only is None
    RosmotorNode.local_sinks = {} if whole and (with_recorder or live is not None) else None
    try:
        nodes = [RecorderNode(cli_args=cli_args)] if with_recorder else []
        if live is not None:
            sinks = RosmotorNode.local_sinks
            for topic in live.topics:
                sinks[topic] = _then(sinks.get(topic), live.sink(topic))
        if wanted('controller'):
            nodes.append(ControllerNode(cli_args=cli_args))
        nodes += [ObserverNode(name, cli_args=cli_args) for name in observers if wanted(name)]
        if wanted('plant'):
            nodes.append(PlantNode(cli_args=cli_args))
        if wanted('sim_clock'):
            nodes.append(SimClockNode(cli_args=cli_args))
    finally:
        RosmotorNode.local_sinks = None
    return nodes


def _then(first, second):
    """
    One sink that calls ``first`` (if any), then ``second``.
    """
    if first is None:
        return second

    def both(data):
        first(data)
        second(data)
    return both


def share_time_source(nodes):
    """
    Let one /clock subscription drive the clocks of all ``nodes`` of this process.

    Every node keeps ``use_sim_time: true`` and its clock follows /clock as
    before; the process just stops deserialising each tick's /clock once per node.
    """
    # A Node has no public accessor of the TimeSource it made for use_sim_time; its own one
    # must be detached, or every node would still take each /clock (test_style checks that
    # the pinned rclpy still has it).
    shared = nodes[0]._time_source
    for n in nodes[1:]:
        n._time_source.detach_node()
        shared.attach_clock(n.get_clock())


def main(args=None):
    """
    Run the composed graph until the recorder holds the last tick.
    """
    argv = sys.argv if args is None else args
    rest = remove_ros_args(argv)[1:]
    live_at = live_file = only = None
    if rest[:1] == ['--nodes'] and len(rest) == 2:
        only = rest[1].split(',')
    elif rest[:1] == ['--live'] and len(rest) in (2, 4) and rest[2:3] in ([], ['--live-file']):
        live_at, live_file = rest[1], (rest[3] if len(rest) == 4 else None)
    elif rest:
        print('composed: usage: composed [--nodes NODE,... | --live [HOST:]PORT '
              '[--live-file FILE]] --ros-args --params-file FILE', file=sys.stderr)
        return 2
    cli_args = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    ensure_localhost()
    die_with_parent_if_asked()
    rclpy.init(args=argv)
    nodes = []
    code = 0
    view = None
    try:
        files = [a for i, a in enumerate(cli_args) if i and cli_args[i - 1] == '--params-file']
        cfg = config_mod.load(files[-1] if files else None)
        observers = cfg['controller']['observers']
        if live_at is not None:
            from rosmotor.nodes import live
            view = live.for_run(cfg, *live.parse_address(live_at))
            if live_file:
                live.write_summary(live_file, view.summary())
        nodes = build(list(observers), cli_args, live=view, only=only)
        share_time_source(nodes)
        recorder = nodes[0] if nodes[0].get_name() == 'recorder' else None

        def until():
            # Without the recorder here, the launcher stops this part of the graph.
            return (recorder is not None and recorder.done) or RosmotorNode.failed
        spin(nodes, until=until)
        bad = [n.get_name() for n in nodes if n.exit_code]
        if bad:
            print('composed: node %s failed; run stopped' % ', '.join(bad), file=sys.stderr)
            code = max(n.exit_code for n in nodes)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (config_mod.ConfigError, BagError, OSError, RosmotorError) as e:
        print('composed: %s' % e, file=sys.stderr)
        code = 2
    finally:
        for n in nodes:
            n.close()
            n.destroy_node()
        rclpy.try_shutdown()
        if view is not None:
            if live_file:
                from rosmotor.nodes.live import write_summary
                write_summary(live_file, view.summary())
            view.close()
    return code


if __name__ == '__main__':
    sys.exit(main())
