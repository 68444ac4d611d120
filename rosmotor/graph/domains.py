"""
DDS settings for every process rosmotor starts: localhost-only discovery and a
ROS_DOMAIN_ID no other rosmotor run on this machine holds.

A domain is held by an flock on ``$TMPDIR/rosmotor-domains/<id>.lock`` for the
life of the holder, so two launches (or two test runs) never share one.
"""
import fcntl
import ipaddress
import os
import random
import re
import tempfile

from rosmotor.errors import RosmotorError
from rosmotor.nodes.env import ensure_localhost, EXIT_FOREIGN_GRAPH, LOCALHOST  # noqa: F401
from rosmotor.wire import bag as bag_mod
from rosmotor.wire.bag import BagInUse  # noqa: F401 - what reserve_bag raises

# Fast DDS maps domain ids to UDP ports; ids 1..101 stay clear of ephemeral ports.
DOMAIN_RANGE = range(1, 102)
#: The largest domain id Fast DDS maps to UDP ports on Linux.
DOMAIN_MAX = 232


def _lock_dir():
    d = os.path.join(tempfile.gettempdir(), 'rosmotor-domains')
    os.makedirs(d, exist_ok=True)
    return d


class DomainLease:
    """
    A held ROS_DOMAIN_ID; release() (or process exit) frees it.
    """

    def __init__(self, domain_id, fd):
        self.domain_id, self._fd = domain_id, fd

    def release(self):
        """
        Give the domain back.
        """
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _try_lock(path):
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def lease(exclude=()):
    """
    Hold a domain id that no other rosmotor process holds.

    Raises
    ------
    RuntimeError
        If every id in :data:`DOMAIN_RANGE` is held.
    """
    ids = [i for i in DOMAIN_RANGE if i not in exclude]
    random.shuffle(ids)
    for i in ids:
        fd = _try_lock(os.path.join(_lock_dir(), '%d.lock' % i))
        if fd is None:
            continue
        # A graph may outlive the lease it was started in (its leaser was SIGKILLed, as a
        # Dask worker can be): its domain is not free until that graph ends.
        graph = _try_lock(_graph_lock_path(i))
        if graph is None:
            os.close(fd)
            continue
        os.close(graph)
        return DomainLease(i, fd)
    raise RuntimeError('no free ROS_DOMAIN_ID in %d..%d' % (DOMAIN_RANGE[0], DOMAIN_RANGE[-1]))


def _graph_lock_path(domain_id):
    # One lock per network namespace: two halves of a graph in namespaces of one machine
    # (the tests of a graph on two hosts) are on two hosts as far as DDS goes.
    return os.path.join(_lock_dir(), '%d.graph%s.lock' % (domain_id, netns_tag()))


class DomainError(RosmotorError):
    """
    ``ROS_DOMAIN_ID`` holds something that is not a ROS domain id.
    """


def user_domain():
    """
    The domain the user set in ``ROS_DOMAIN_ID``, or None when it is unset or empty.

    Raises
    ------
    DomainError
        If it is not a whole number from 0 to :data:`DOMAIN_MAX`.
    """
    text = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return None
    if len(text) > 1 and text.startswith('0') and text.isdigit():
        # rcl reads the value as C's strtoul(..., 0): 010 is domain 8 and 08 no number at
        # all. Read one way here and another by rcl and every ros2 tool, it would split a graph.
        raise DomainError('ROS_DOMAIN_ID=%r: a leading zero makes rcl read it as an octal '
                          'number; write it without the zero, or unset it to get a free '
                          'domain' % os.environ['ROS_DOMAIN_ID'])
    try:
        value = int(text, 10)
    except ValueError:
        value = -1
    if not 0 <= value <= DOMAIN_MAX:
        raise DomainError('ROS_DOMAIN_ID=%r: not a ROS domain id (a whole number from 0 to %d); '
                          'unset it to get a free domain, or export another one'
                          % (os.environ['ROS_DOMAIN_ID'], DOMAIN_MAX))
    return value


class DomainInUse(RuntimeError):
    """
    Another rosmotor graph runs in the same ROS domain on this machine.
    """


def hold_graph(domain_id):
    """
    Hold ``domain_id`` as the domain of one running graph.

    A domain leased by :func:`lease` is already this process's; a domain the user
    set (``ROS_DOMAIN_ID`` in ``.bashrc``) may be shared, and two graphs in one
    domain would hear each other. Returns a lease to release when the graph ends.

    Raises
    ------
    DomainInUse
        If another rosmotor graph on this machine holds it.
    """
    fd = _try_lock(_graph_lock_path(domain_id))
    if fd is None:
        others = [b for _, d, b, _ in active_runs() if d == domain_id]
        raise DomainInUse(
            'ROS_DOMAIN_ID=%d is in use by another rosmotor graph on this machine%s; two '
            'graphs in one domain would record each other\'s messages: unset ROS_DOMAIN_ID '
            'to get a free domain, or export another one'
            % (domain_id, ' (bag %s)' % others[0] if others else ''))
    return DomainLease(domain_id, fd)


class GraphDomain:
    """
    The domain of one graph of this process, held until :meth:`release`.

    ``domain_id`` given (or ``ROS_DOMAIN_ID`` set) is used as it is; otherwise a
    free domain is leased. Either way no other rosmotor graph of this machine
    can join it (:func:`hold_graph`).

    Raises
    ------
    DomainInUse
        If the given domain is another graph's.
    """

    def __init__(self, domain_id=None):
        if domain_id is None:
            domain_id = user_domain()
        self._held = []
        if domain_id is not None:
            self._held.append(hold_graph(domain_id))
            self.domain_id = domain_id
            return
        skipped = []
        try:
            while not self._held:
                leased = lease(exclude=[s.domain_id for s in skipped])
                try:
                    self._held = [leased, hold_graph(leased.domain_id)]
                except DomainInUse:
                    skipped.append(leased)   # a user-set domain of another graph
        finally:
            for s in skipped:
                s.release()
        self.domain_id = leased.domain_id

    def release(self):
        """
        Give the domain back.
        """
        for h in self._held:
            h.release()
        self._held = []


def reserve_bag(path):
    """
    Hold the output bag of a launch; the nodes it starts may write it (see wire.bag).
    """
    return bag_mod.reserve_bag(path, share=True)


def child_env(domain_id=None, base=None, peers=None):
    """
    Environment for a child process: localhost-only discovery unless the user
    chose otherwise, ``domain_id`` if given, and ``peers`` (:func:`peer_env`) if given.
    """
    env = dict(os.environ if base is None else base)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', LOCALHOST)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    if peers:
        env.update(peer_env(peers))
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def netns_tag() -> str:
    """
    A tag naming this process's network namespace (``''`` where it cannot be read).

    Graph locks carry it: two network namespaces of one machine are two hosts to DDS.
    """
    try:
        return '.net%d' % os.stat('/proc/self/ns/net').st_ino
    except OSError:
        return ''


class PeerError(RosmotorError):
    """
    A ``--peers`` value that names no host; the message says which.
    """


# A host name: dot-separated labels of letters, digits and inner hyphens (RFC 1123).
_HOST = re.compile(r'^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?'
                   r'(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$')


def _is_host(text: str) -> bool:
    try:
        ipaddress.ip_address(text)   # IPv4, or IPv6 (``::1``, ``fe80::2``)
        return True
    except ValueError:
        return bool(_HOST.match(text))


def parse_peers(text: str) -> list:
    """
    The hosts of ``--peers HOST[,HOST...]`` (addresses or host names).

    Raises
    ------
    PeerError
        In one line naming the first entry that is no host.
    """
    hosts = [h.strip() for h in text.split(',')]
    for h in hosts:
        if not _is_host(h):
            raise PeerError('--peers %s: %s is not a host name or address (give HOST[,HOST...],'
                            ' e.g. --peers 192.168.1.20)' % (text, repr(h) if h else 'an empty '
                                                             'entry'))
    return hosts


def peer_env(peers) -> dict:
    """
    What ``--peers`` sets: DDS also discovers ``peers``; automatic discovery stays local.

    ``ROS_STATIC_PEERS`` lists the other hosts of the graph; with
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` nothing is multicast to the
    network, and only those hosts are contacted (seen with Fast DDS, Jazzy).
    """
    return {'ROS_AUTOMATIC_DISCOVERY_RANGE': LOCALHOST, 'ROS_STATIC_PEERS': ';'.join(peers)}


def _runs_dir():
    d = os.path.join(tempfile.gettempdir(), 'rosmotor-runs')
    os.makedirs(d, exist_ok=True)
    return d


def register_run(domain_id, bag, ticks=0):
    """
    Announce a running launch and its progress (``rosmotor param set`` finds
    its domain here). Returns the path to remove when the run ends.
    """
    path = os.path.join(_runs_dir(), '%d.run' % os.getpid())
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        f.write('%d %d %s\n' % (domain_id, ticks, bag))
    os.replace(tmp, path)
    return path


def active_runs():
    """
    ``[(pid, domain_id, bag, ticks_recorded), ...]`` of launches running on this machine.
    """
    out = []
    for name in sorted(os.listdir(_runs_dir())):
        if not name.endswith('.run'):
            continue
        pid = int(name[:-4])
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            # A launch that was killed left its marker behind.
            try:
                os.remove(os.path.join(_runs_dir(), name))
            except OSError:
                pass
            continue
        except PermissionError:
            pass
        try:
            with open(os.path.join(_runs_dir(), name)) as f:
                domain, ticks, bag = f.read().strip().split(' ', 2)
            out.append((pid, int(domain), bag, int(ticks)))
        except (OSError, ValueError):
            continue
    return out
