"""
Two hosts on one machine: network namespaces joined by a veth pair, made and removed here.

Each namespace has only its loopback and its end of the pair, with an address that exists
nowhere else, so DDS traffic between the two stays inside them. Processes started in a
namespace get a host name of their own (a UTS namespace), as two machines would have.
``rosmotor bench`` times the graph split across them; the tests of a graph on two hosts
run in them.
"""
import contextlib
import os
import subprocess
from typing import Iterator, List, Optional, Sequence, Tuple

from rosmotor.errors import RosmotorError

#: The two hosts: name, address and namespace suffix.
HOSTS = (('robot', '10.231.0.1', 'a'), ('desk', '10.231.0.2', 'b'))


class NetnsUnavailable(RosmotorError):
    """
    Network namespaces cannot be made here (not root, or no ``ip netns``); says why.
    """


def _ip(*args: str, check: bool = True) -> 'subprocess.CompletedProcess[str]':
    r = subprocess.run(['ip'] + list(args), capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise OSError('ip %s: %s' % (' '.join(args), r.stderr.strip()))
    return r


class Host:
    """
    One side: a network namespace with one end of the veth pair.
    """

    def __init__(self, name: str, address: str, ns: str, dev: str) -> None:
        self.name, self.address, self.ns, self.dev = name, address, ns, dev
        self.peer: Optional['Host'] = None

    def command(self, cmd: Sequence[str]) -> List[str]:
        """
        ``cmd`` run in this host's namespace, under this host's name (it execs ``cmd``).
        """
        return ['ip', 'netns', 'exec', self.ns, 'unshare', '--uts', 'sh', '-c',
                'hostname "$0" && exec "$@"', self.name] + list(cmd)

    def popen(self, cmd: Sequence[str], env: dict, **kw: object) -> 'subprocess.Popen[str]':
        """
        Start ``cmd`` on this host in a session of its own (stop it by its PID).
        """
        kw.setdefault('stdout', subprocess.PIPE)
        kw.setdefault('stderr', subprocess.PIPE)
        return subprocess.Popen(self.command(cmd), env=env, text=True, start_new_session=True,
                                **kw)  # type: ignore[call-overload]

    def link(self, up: bool) -> None:
        """
        Set this host's end of the pair up or down.
        """
        _ip('-n', self.ns, 'link', 'set', self.dev, 'up' if up else 'down')

    def throttle(self, spec: Sequence[str]) -> None:
        """
        ``tc qdisc add dev DEV root tbf SPEC...`` on this host's end of the pair.
        """
        r = subprocess.run(['ip', 'netns', 'exec', self.ns, 'tc', 'qdisc', 'add', 'dev',
                            self.dev, 'root', 'tbf'] + list(spec),
                           capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            raise OSError('tc qdisc add dev %s root tbf %s: %s'
                          % (self.dev, ' '.join(spec), r.stderr.strip()))


@contextlib.contextmanager
def two_hosts() -> Iterator[Tuple[Host, Host]]:
    """
    Two :class:`Host` joined by a veth pair, for the block; removed afterwards, always.

    Raises
    ------
    NetnsUnavailable
        Where namespaces cannot be made, saying why.
    """
    if os.geteuid() != 0:
        raise NetnsUnavailable('two hosts in network namespaces need root (ip netns add)')
    tag = '%d' % os.getpid()
    names = ['rmh%s%s' % (tag, s) for _, _, s in HOSTS]
    made = []
    try:
        try:
            for ns in names:
                _ip('netns', 'add', ns)
                made.append(ns)
            _ip('link', 'add', names[0], 'type', 'veth', 'peer', 'name', names[1])
        except (OSError, subprocess.SubprocessError) as e:
            raise NetnsUnavailable('cannot make network namespaces here: %s' % e) from None
        hosts = []
        for (name, address, _), ns in zip(HOSTS, names):
            _ip('link', 'set', ns, 'netns', ns)
            _ip('-n', ns, 'addr', 'add', address + '/24', 'dev', ns)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', ns, 'up')
            hosts.append(Host(name, address, ns, ns))
        hosts[0].peer, hosts[1].peer = hosts[1], hosts[0]
        yield hosts[0], hosts[1]
    finally:
        # Deleting a namespace deletes its end of the pair, and with it the pair.
        for ns in made:
            _ip('netns', 'del', ns, check=False)
        if made:
            _ip('link', 'del', names[0], check=False)
