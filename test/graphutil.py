"""Helpers for tests that run the node graph: start launches, compare bags."""
import os
import subprocess
import sys

from rosmotor.bag import read_raw

BIN = os.path.join(os.path.dirname(sys.executable), 'rosmotor')


def rosmotor(args, env, timeout=240, check=True):
    """
    Run the rosmotor command; returns the CompletedProcess (text).
    """
    r = subprocess.run([BIN] + list(args), env=env, capture_output=True, text=True,
                       timeout=timeout)
    if check:
        assert r.returncode == 0, 'rosmotor %s failed (%d):\n%s\n%s' % (
            ' '.join(args), r.returncode, r.stdout, r.stderr)
    return r


def start(args, env):
    """
    Start a rosmotor command in the background (own session; stop by PID).
    """
    return subprocess.Popen([BIN] + list(args), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def assert_same_bag(a, b, topics=None):
    """
    Every topic of two bags holds the same messages, byte for byte, same log times.
    """
    ra, rb = read_raw(a, topics), read_raw(b, topics)
    assert sorted(ra) == sorted(rb)
    for topic in ra:
        assert len(ra[topic]) == len(rb[topic]), topic
        for i, (x, y) in enumerate(zip(ra[topic], rb[topic])):
            assert x == y, '%s: message %d differs (%r vs %r)' % (topic, i, x, y)
