"""Shared fixtures: DDS stays on loopback, every graph test gets its own domain."""
import os
import sys

import pytest

# Every rclpy process of the suite (this one and its children) is localhost-only.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


@pytest.fixture
def domain():
    """
    A ROS_DOMAIN_ID held for this test only.
    """
    from rosmotor.graph.domains import lease
    held = lease(exclude=(int(os.environ.get('ROS_DOMAIN_ID', '0')),))
    yield held.domain_id
    held.release()


@pytest.fixture
def ros_env(domain):
    """
    Environment for child processes of this test (localhost-only, own domain).
    """
    from rosmotor.graph.domains import child_env
    return child_env(domain)


@pytest.fixture
def rosmotor_bin():
    """
    Path of the installed ``rosmotor`` executable of this environment.
    """
    path = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    assert os.path.exists(path), 'rosmotor is not installed in %s' % sys.prefix
    return path
