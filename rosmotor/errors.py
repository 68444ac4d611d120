"""
The one base class of every error rosmotor reports to a user.

Each module raises its own subclass (rosbags-style typed errors per module);
the command line prints any of them as one line and exits with its code.
"""


class RosmotorError(Exception):
    """
    A request that cannot be carried out; ``str(e)`` is the one line to print.

    Attributes
    ----------
    exit_code : int
        Exit status of the command that met it.
    prefix : str
        Text printed before the message (after ``rosmotor:``).
    """

    exit_code = 2
    prefix = ''
