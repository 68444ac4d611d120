"""
Reserving an output bag: one rosmotor process on this machine writes a given bag.
"""
from contextlib import suppress
import fcntl
import hashlib
import os
import tempfile

from rosmotor.wire.bag.base import BagError


def check_bag_path(bag: str) -> None:
    """
    Refuse an output bag path that exists or whose parent is not a directory.
    """
    if os.path.lexists(bag):
        raise BagError('bag %s: already exists (choose a new directory)' % bag)
    parent = os.path.dirname(os.path.abspath(bag))
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise BagError('bag %s: parent %s is not a directory' % (bag, parent))
    if not os.path.isdir(parent):
        raise BagError('bag %s: parent directory %s does not exist' % (bag, parent))


class BagInUse(BagError):
    """
    Another rosmotor process on this machine is writing the same bag.
    """


#: The process whose reservations the processes it starts may write (see reserve_bag).
HOLDER_ENV = 'ROSMOTOR_BAG_HOLDER'


def _lock_path(path):
    d = os.path.join(tempfile.gettempdir(), 'rosmotor-bags')
    os.makedirs(d, exist_ok=True)
    real = os.path.realpath(path)
    return os.path.join(d, hashlib.sha256(real.encode('utf-8', 'surrogateescape'))
                        .hexdigest()[:32] + '.lock')


class BagReservation:
    """
    A held output bag path; :meth:`release` (or the process's exit) gives it back.

    Attributes
    ----------
    path : str
        The bag.
    held : bool
        False when a parent process holds the path (this one writes for it).
    """

    def __init__(self, path, lock, fd):
        self.path, self._lock, self._fd = path, lock, fd
        self.held = fd is not None

    def release(self) -> None:
        """
        Give the bag back and remove its lock file.
        """
        if self._fd is not None:
            # Removed while still held: a process that opened it meanwhile finds, once it
            # gets the lock, that the path names another file, and starts again.
            with suppress(OSError):
                os.unlink(self._lock)
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def reserve_bag(path: str, handed_over: bool = False, share: bool = False) -> 'BagReservation':
    """
    Hold the output bag ``path`` for this process, atomically.

    Two runs started together into the same bag both see it absent; only one
    gets the reservation, so the other is refused before anything is written.
    The reservation is an flock on ``$TMPDIR/rosmotor-bags/<hash>.lock``, a
    file removed on :meth:`BagReservation.release`.

    Parameters
    ----------
    handed_over : bool
        Accept a bag held by the process named in :data:`HOLDER_ENV` (the
        launcher of this recorder) instead of refusing it.
    share : bool
        Name this process in :data:`HOLDER_ENV`, so that the processes it
        starts from now on (a launcher's recorder) may write its bags.

    Raises
    ------
    BagInUse
        If another rosmotor process holds it.
    """
    lock = _lock_path(path)
    for _ in range(100):
        fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).strip()
            os.close(fd)
            if handed_over and holder and holder == os.environ.get(HOLDER_ENV, '').encode():
                return BagReservation(path, lock, None)
            raise BagInUse('bag %s: another rosmotor run is writing it (choose a new '
                           'directory)' % path) from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            me = str(os.getpid()).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, me + b'\n', 0)
            if share:
                os.environ[HOLDER_ENV] = me.decode()
            return BagReservation(path, lock, fd)
        # Its holder removed the file between our open and our lock: open it anew.
        os.close(fd)
    raise BagInUse('bag %s: its reservation %s keeps changing' % (path, lock))
