"""Two hosts on one machine: network namespaces joined by a veth pair, made and removed here.

Each namespace has only its loopback and its end of the pair, with an address that exists
nowhere else, so DDS traffic between the two stays inside them. Processes started in a
namespace get a host name of their own (a UTS namespace), as two machines would have.
"""
import os
import subprocess

import pytest

from graphutil import BIN

#: The two hosts: name, address and namespace suffix.
HOSTS = (('robot', '10.231.0.1', 'a'), ('desk', '10.231.0.2', 'b'))


def _ip(*args, check=True):
    r = subprocess.run(['ip'] + list(args), capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise OSError('ip %s: %s' % (' '.join(args), r.stderr.strip()))
    return r


class Host:
    """
    One side: a network namespace with one end of the veth pair.
    """

    def __init__(self, name, address, ns, dev, peer):
        self.name, self.address, self.ns, self.dev, self.peer = name, address, ns, dev, peer

    def popen(self, args, env):
        """
        Start ``rosmotor ARGS`` on this host (the PID is rosmotor's; stop it by PID).
        """
        cmd = ['ip', 'netns', 'exec', self.ns, 'unshare', '--uts', 'sh', '-c',
               'hostname "$0" && exec "$@"', self.name, BIN] + list(args)
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)

    def link(self, up):
        """
        Set this host's end of the pair up or down.
        """
        _ip('-n', self.ns, 'link', 'set', self.dev, 'up' if up else 'down')

    def throttle(self, spec):
        """
        ``tc qdisc add dev DEV root tbf SPEC...`` on this host's end of the pair.
        """
        r = subprocess.run(['ip', 'netns', 'exec', self.ns, 'tc', 'qdisc', 'add', 'dev',
                            self.dev, 'root', 'tbf'] + list(spec),
                           capture_output=True, text=True, timeout=20)
        assert r.returncode == 0, r.stderr


def two_hosts():
    """
    Yield ``(a, b)``: two :class:`Host` joined by a veth pair; removed afterwards, always.

    Skips the test, in one line saying why, where namespaces cannot be made.
    """
    if os.geteuid() != 0:
        pytest.skip('two hosts in network namespaces need root (ip netns add)')
    tag = '%d' % os.getpid()
    names = ['rmh%s%s' % (tag, s) for _, _, s in HOSTS]
    made = []
    try:
        try:
            for ns in names:
                _ip('netns', 'add', ns)
                made.append(ns)
            _ip('link', 'add', names[0], 'type', 'veth', 'peer', 'name', names[1])
        except OSError as e:
            pytest.skip('cannot make network namespaces here: %s' % e)
        hosts = []
        for (name, address, _), ns in zip(HOSTS, names):
            _ip('link', 'set', ns, 'netns', ns)
            _ip('-n', ns, 'addr', 'add', address + '/24', 'dev', ns)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', ns, 'up')
            hosts.append(Host(name, address, ns, ns, None))
        hosts[0].peer, hosts[1].peer = hosts[1], hosts[0]
        yield tuple(hosts)
    finally:
        # Deleting a namespace deletes its end of the pair, and with it the pair.
        for ns in made:
            _ip('netns', 'del', ns, check=False)
        if made:
            _ip('link', 'del', names[0], check=False)
