"""
``rosmotor reference``: the in-process reference loop, recorded to a bag.
"""
import sys
import time

from rosmotor.cli.common import add_run_flags, default_bag, run_config
from rosmotor.progress import TickProgress


def cmd_reference(args):
    """
    ``rosmotor reference``: the in-process reference loop, recorded to a bag.
    """
    from rosmotor.errors import RosmotorError
    from rosmotor.sim.reference import run_to_bag
    from rosmotor.wire.bag import BagError, BagWriteError, EXIT_DISK, failed_bag
    cfg = run_config(args)
    bag = args.bag or default_bag('reference', cfg)
    t0 = time.monotonic()
    prog = None if args.quiet else TickProgress(sys.stderr, cfg['sim_clock']['dt'], 'reference')
    try:
        n = run_to_bag(cfg, bag, progress=prog)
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
    print('reference: %d ticks in %.1f s wall -> %s' % (n, time.monotonic() - t0, bag))
    return 0


def register(sub):
    """
    Add ``reference`` to the subcommand parsers ``sub``.
    """
    ref = sub.add_parser('reference', help='in-process reference loop (no ROS) to a bag')
    add_run_flags(ref)
    ref.add_argument('--quiet', action='store_true', help='no progress line')
    ref.set_defaults(func=cmd_reference)
