"""
``rosmotor reference``: the in-process reference loop, recorded to a bag.
"""
import argparse
import sys
import time
from typing import Sequence

from rosmotor import signals
from rosmotor.cli.common import add_run_flags, default_bag, run_config, Subparsers
from rosmotor.cli.diskspace import check_room
from rosmotor.progress import TickProgress


def cmd_reference(args: argparse.Namespace) -> int:
    """
    ``rosmotor reference``: the in-process reference loop, recorded to a bag.
    """
    from rosmotor.errors import RosmotorError
    from rosmotor.sim.reference import run_to_bag
    from rosmotor.wire.bag import BagError, BagWriteError, EXIT_DISK, failed_bag
    cfg = run_config(args)
    bag = args.bag or default_bag('reference', cfg)
    check_room([(cfg, bag)])
    t0 = time.monotonic()
    prog = None if args.quiet else TickProgress(sys.stderr, cfg['sim_clock']['dt'], 'reference')

    def progress(done: int, total: int) -> None:
        if prog is not None:
            prog(done, total)
        # After a whole block is in the bag: SIGTERM stops the run here.
        signals.check()

    try:
        with signals.stop_on_sigterm():
            n = run_to_bag(cfg, bag, progress=progress)
            signals.check()
    except BagWriteError as e:
        # The bag names the path, the cause and what stays readable; a full disk has a
        # code of its own (as the recorder's).
        if prog is not None:
            sys.stderr.write('\n')
        print('rosmotor: reference: %s' % e, file=sys.stderr)
        return EXIT_DISK if e.disk_full else 2
    except BagError:
        raise
    except RosmotorError as e:
        # The run failed part-way: its bag is closed marked failed, with the ticks before.
        if prog is not None:
            sys.stderr.write('\n')
        held = failed_bag(bag, cfg['controller']['observers'])
        kept = ('; bag %s closed marked failed, with the %d tick(s) computed before'
                % (bag, held) if held is not None else '')
        print('rosmotor: reference: %s%s' % (e.describe() if hasattr(e, 'describe') else e,
                                             kept), file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt as e:
        return stopped('reference', e, bag, cfg['controller']['observers'])
    print('reference: %d ticks in %.1f s wall -> %s' % (n, time.monotonic() - t0, bag))
    return 0


def stopped(label: str, interrupt: BaseException, bag: str,
            observers: Sequence[str]) -> int:
    """
    One line for a run stopped by Ctrl-C or SIGTERM, read from its bag; the exit code.
    """
    import os
    from rosmotor.graph.launch import describe_bag
    from rosmotor.wire.bag import bag_holds
    term = isinstance(interrupt, signals.Terminated)
    holds = bag_holds(bag, observers) if os.path.isdir(bag) else None
    print('%s: stopped by %s; %s' % (label, 'SIGTERM' if term else 'Ctrl-C',
                                     describe_bag(bag, holds)), file=sys.stderr)
    return signals.EXIT_SIGTERM if term else 130


def register(sub: 'Subparsers') -> None:
    """
    Add ``reference`` to the subcommand parsers ``sub``.
    """
    ref = sub.add_parser('reference', help='in-process reference loop (no ROS) to a bag')
    add_run_flags(ref)
    ref.add_argument('--quiet', action='store_true', help='no progress line')
    ref.set_defaults(func=cmd_reference)
