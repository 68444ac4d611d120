"""
The janitor of a grid run's work directory: removes it if the worker dies first.

``python -m rosmotor.graph.janitor WORK WORKER_PID LAUNCH_PID``, started by
:func:`rosmotor.graph.cluster.graph_run` in a session of its own. It waits for
the worker to end, then for the run's launch (which closes its bag when its
parent dies), then removes WORK. A worker that ends the run itself removes
WORK and stops the janitor; a SIGKILLed worker cannot, and leaves it to this.
"""
import os
import select
import shutil
import sys


def wait_for_exit(pid):
    """
    Block until process ``pid`` has ended (at once if it has already).
    """
    try:
        fd = os.pidfd_open(pid)
    except (ProcessLookupError, OSError):
        return
    try:
        # A pidfd turns readable when its process ends.
        select.select([fd], [], [])
    finally:
        os.close(fd)


def main(argv=None):
    """
    Wait for the worker, then the launch; remove the work directory.
    """
    work, worker, launch = (argv if argv is not None else sys.argv[1:])[:3]
    wait_for_exit(int(worker))
    wait_for_exit(int(launch))
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
