"""
What the bag modules share: the names of a rosmotor bag's parts and the errors of bags.
"""
from contextlib import suppress
import errno
import glob
import os
from typing import List, Optional, Tuple

from rosmotor.errors import RosmotorError
from rosmotor.wire import msgs

RUN_FILE = 'rosmotor_run.yaml'
FORMAT = 'rosmotor-bag-1'
#: Left in the bag directory when writing failed part-way; its name ends with the errno
#: name (a full disk may leave no room for its text, but a name needs no data block).
WRITE_ERROR_MARKER = 'rosmotor_write_error'
#: Errors that mean the disk (or the user's quota) is full.
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
#: Exit code of a command or node stopped because its bag's disk is full.
EXIT_DISK = 4
#: ``[(topic, shape), ...]`` of a tick (:func:`rosmotor.wire.msgs.lockstep_layout`).
Layout = List[Tuple[str, Optional[msgs.Shape]]]
#: The custom_data key and run-description key of a bag whose run failed.
FAILED = 'failed'
#: The file beside a graph run's run description in which the launcher says why the run
#: failed (a node diverged): the recorder then closes the bag marked failed.
FAILED_MARKER = 'failed'


class BagError(RosmotorError):
    """
    A bag that cannot be written or read; the message names the file and the problem.
    """


class BagWriteError(BagError):
    """
    Writing a bag failed part-way; what was written before stays readable.

    Attributes
    ----------
    path : str
        The bag directory.
    cause : OSError
        The error of the write.
    readable : int
        Complete ticks readable from the MCAP stream after the failure.
    """

    def __init__(self, path, cause, readable, text=None):
        super().__init__(text or 'bag %s: cannot write (%s); the bag is not closed, %d '
                         'complete tick(s) are readable (rosmotor bag info %s)'
                         % (path, describe_os_error(cause), readable, path))
        self.path, self.cause, self.readable = path, cause, readable

    @property
    def disk_full(self):
        """
        True when the cause is a full disk or quota.
        """
        return self.cause.errno in DISK_FULL


def describe_os_error(e):
    """
    ``strerror [ENAME]`` of an OSError, or its text.
    """
    if e.errno is None:
        return str(e)
    return '%s [%s]' % (e.strerror or os.strerror(e.errno),
                        errno.errorcode.get(e.errno, e.errno))


def write_error(path):
    """
    The write error a writer left in bag directory ``path``, or None.
    """
    found = sorted(glob.glob(os.path.join(glob.escape(path), WRITE_ERROR_MARKER + '*')))
    if not found:
        return None
    text = ''
    with suppress(OSError):
        with open(found[0], encoding='utf-8', errors='replace') as f:
            text = f.read().strip()
    if text:
        return text
    name = os.path.basename(found[0])[len(WRITE_ERROR_MARKER) + 1:]
    code = getattr(errno, name, None) if name.isupper() else None
    if code is not None:
        return '%s [%s]' % (os.strerror(code), name)
    return 'cause not recorded'


def describe_failure(error: BaseException) -> str:
    """
    One line for what ended a run: its own message, or its type and message.
    """
    if isinstance(error, RosmotorError):
        text = error.describe() if hasattr(error, 'describe') else str(error)
        return text or type(error).__name__
    text = str(error)
    return type(error).__name__ + (': ' + text if text else '')


def mark_run_failed(run_file: str, why: str) -> None:
    """
    Say, beside the run description ``run_file``, that the run failed and why.

    Written whole (a temporary file, then renamed), so a reader sees all of it or nothing.
    """
    marker = os.path.join(os.path.dirname(run_file), FAILED_MARKER)
    with open(marker + '.tmp', 'w', encoding='utf-8') as f:
        f.write(why.strip() + '\n')
    os.replace(marker + '.tmp', marker)


def run_failure(run_file: str) -> Optional[str]:
    """
    Why the run of ``run_file`` failed (:func:`mark_run_failed`), or None.
    """
    if not run_file:
        return None
    try:
        with open(os.path.join(os.path.dirname(run_file), FAILED_MARKER),
                  encoding='utf-8') as f:
            return f.read().strip() or None
    except OSError:
        return None
