"""The code follows the project's style: flake8 at 99 columns, google import order, and mypy
on the plugin interface."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.timeout(120)
def test_flake8_clean():
    r = subprocess.run([sys.executable, '-m', 'flake8', 'rosmotor', 'test',
                        'scripts/flake_check.py', 'setup.py', '--max-line-length', '99',
                        '--import-order-style', 'google',
                        '--application-import-names', 'rosmotor,graphutil'],
                       cwd=ROOT, capture_output=True, text=True, timeout=110)
    assert r.returncode == 0, r.stdout + r.stderr


#: Checked with every function annotated: the core, the command line, and the interface a
#: plugin implements and calls, with the example plugin written on it.
TYPED = ['rosmotor/core', 'rosmotor/cli', 'rosmotor/observers', 'rosmotor/errors.py',
         'rosmotor/signals.py', 'rosmotor/progress.py', 'rosmotor/sim/batch.py',
         'examples/rosmotor_hg_observer/rosmotor_hg_observer/hg.py']


@pytest.mark.timeout(600)
def test_mypy_on_the_typed_modules():
    r = subprocess.run([sys.executable, '-m', 'mypy', '--follow-imports=silent',
                        '--ignore-missing-imports', '--no-incremental',
                        '--disallow-untyped-defs'] + TYPED,
                       cwd=ROOT, capture_output=True, text=True, timeout=590)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_pinned_rclpy_still_has_the_two_private_attributes_rosmotor_reads():
    """Node._parameter_overrides (nodes/base.py) and Node._time_source (nodes/composed.py)."""
    import inspect
    from rclpy.node import Node
    from rclpy.time_source import TimeSource
    src = inspect.getsource(Node.__init__)
    assert 'self._parameter_overrides = self.__node.get_parameters(Parameter)' in src
    assert 'self._time_source = TimeSource(node=self)' in src
    assert callable(TimeSource.detach_node) and callable(TimeSource.attach_clock)
