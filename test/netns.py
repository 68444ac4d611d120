"""Two hosts on one machine for the tests (rosmotor.bench.netns), skipped where impossible."""
import pytest

from rosmotor.bench.netns import NetnsUnavailable, two_hosts as _two_hosts


def two_hosts():
    """
    Yield ``(a, b)``: two hosts joined by a veth pair; removed afterwards, always.

    Skips the test, in one line saying why, where namespaces cannot be made.
    """
    try:
        with _two_hosts() as hosts:
            yield hosts
    except NetnsUnavailable as e:
        pytest.skip(str(e))
