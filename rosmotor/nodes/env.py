"""
The environment of a node process: localhost-only discovery, ending with its starter.

These are what every node's ``main()`` does before rclpy starts, and the exit
code a node uses to say it met another graph; the launcher (``rosmotor.graph``)
sets up the same environment for the processes it starts.
"""
import os
import signal

#: The discovery range every rosmotor process uses unless the user set one.
LOCALHOST = 'LOCALHOST'
#: Exit code of a node that found another graph in its domain (it then stops the run).
EXIT_FOREIGN_GRAPH = 5
#: Set in a child's environment: the node asks the kernel for SIGTERM when its parent
#: dies (``ros2 run`` starts the node, so the launcher cannot ask for it).
DIE_WITH_PARENT_ENV = 'ROSMOTOR_DIE_WITH_PARENT'
PR_SET_PDEATHSIG = 1


def prctl(option: int, value: int) -> bool:
    """
    Linux ``prctl(option, value)``; False where it is not available or refused.
    """
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(option, value, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def ensure_localhost() -> None:
    """
    Make this process localhost-only unless the user set a range on purpose.
    """
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', LOCALHOST)


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """
    Ask the kernel to send ``sig`` to this process when its parent ends.
    """
    return prctl(PR_SET_PDEATHSIG, int(sig))


def die_with_parent_if_asked() -> None:
    """
    :func:`die_with_parent` when the starter asked for it through the environment.

    Called by every node's ``main()``: through ``ros2 run`` the node is a
    grandchild of the launcher, and only the node itself can make the request.
    """
    if os.environ.get(DIE_WITH_PARENT_ENV) == '1':
        die_with_parent()
