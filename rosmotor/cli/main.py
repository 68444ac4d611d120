"""
The ``rosmotor`` command line: one module per command, each with ``register(sub)``.

Every subcommand reports bad input as one line naming what is wrong and exits
non-zero (:class:`rosmotor.errors.RosmotorError` and its exit code); tracebacks
are for bugs only. The command modules import rclpy and matplotlib inside their
handlers only.
"""
import argparse
import os
import sys
from typing import Optional, Sequence

from rosmotor.cli import (bag, bench, common, compare, grid, launch, paper, paper_report,
                          param, reference, replay, sweep)
from rosmotor.core.loop import DivergenceError
from rosmotor.errors import RosmotorError
from rosmotor.graph import domains

COMMANDS = (reference, launch, paper, param, bag, replay, compare, sweep, grid, paper_report,
            bench)
# Commands that join the user's ROS domain (``ROS_DOMAIN_ID``) in this process.
JOIN_USER_DOMAIN = ('launch', 'replay', 'param')


def build_parser() -> argparse.ArgumentParser:
    """
    The argument parser of every subcommand.
    """
    p = argparse.ArgumentParser(prog='rosmotor', description=(
        'I&I, sliding-mode and other adaptive observers in a ROS 2 closed loop '
        '(Ortega, Fang, Romero).'))
    sub = p.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for module in COMMANDS:
        module.register(sub)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Entry point of the ``rosmotor`` console script.
    """
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(common.join_negative_values(argv))
    try:
        if args.command in JOIN_USER_DOMAIN:
            domains.user_domain()   # a bad value is refused before anything starts
        return args.func(args) or 0
    except DivergenceError as e:
        print('rosmotor: %s; run stopped' % e, file=sys.stderr)
        return 3
    except RosmotorError as e:
        print('rosmotor: %s%s' % (e.prefix, e), file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print('rosmotor: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our output went away (``| head``): stop quietly, as cat does.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == '__main__':
    sys.exit(main())
