"""The code follows the project's style: flake8 at 99 columns, google import order."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.timeout(120)
def test_flake8_clean():
    r = subprocess.run([sys.executable, '-m', 'flake8', 'rosmotor', 'test', 'setup.py',
                        '--max-line-length', '99', '--import-order-style', 'google',
                        '--application-import-names', 'rosmotor,graphutil'],
                       cwd=ROOT, capture_output=True, text=True, timeout=110)
    assert r.returncode == 0, r.stdout + r.stderr
