"""
rosmotor is a real ROS 2 ament_python package: ``colcon build`` installs it.
"""
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
EXECUTABLES = ('rosmotor', 'sim_clock', 'plant', 'ii_observer', 'sm_observer', 'ekf_observer',
               'observer', 'controller', 'recorder')
# Not part of the package source: environments, build products, outputs.
IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'bags', 'out',
                                '__pycache__', '*.egg-info', '.pytest_cache')


@pytest.mark.timeout(900)
def test_colcon_build_installs_the_executables(tmp_path):
    """
    A workspace with the package in src/rosmotor builds; install/ holds the ROS 2 layout.
    """
    colcon = os.path.join(BIN, 'colcon')
    assert os.access(colcon, os.X_OK), 'colcon is not installed in %s' % sys.prefix
    ws = tmp_path / 'ws'
    shutil.copytree(ROOT, str(ws / 'src' / 'rosmotor'), ignore=IGNORE)
    env = dict(os.environ, PATH=BIN + os.pathsep + os.environ.get('PATH', ''))
    env.pop('PYTHONPATH', None)
    proc = subprocess.run([colcon, 'build', '--base-paths', 'src', '--event-handlers',
                           'console_direct+'], cwd=str(ws), env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    prefix = ws / 'install' / 'rosmotor'
    lib = prefix / 'lib' / 'rosmotor'
    for name in EXECUTABLES:
        path = lib / name
        assert path.is_file(), '%s missing from %s' % (name, lib)
        assert os.access(str(path), os.X_OK), '%s is not executable' % path
    share = prefix / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'rosmotor').is_file()
    assert (share / 'rosmotor' / 'package.xml').is_file()
    assert (share / 'rosmotor' / 'config' / 'paper.yaml').is_file()
    # The installed package runs on its own: its modules and its share/ config.
    site = [str(p) for p in (prefix / 'lib').glob('python3*/site-packages')]
    assert len(site) == 1, site
    run_env = dict(env, PYTHONPATH=site[0], AMENT_PREFIX_PATH=str(prefix))
    probe = subprocess.run(
        [sys.executable, '-c', 'import rosmotor, rosmotor.config as c; '
         'print(rosmotor.__file__); print(c.default_config_path())'],
        cwd=str(tmp_path), env=run_env, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    module, cfg = probe.stdout.split()
    assert module.startswith(site[0]) and cfg.startswith(str(share)), probe.stdout
    bag = str(tmp_path / 'bag')
    ref = subprocess.run([str(lib / 'rosmotor'), 'reference', '--quiet', '--duration', '0.01',
                          '--bag', bag], cwd=str(tmp_path), env=run_env, capture_output=True,
                         text=True, timeout=120)
    assert ref.returncode == 0, ref.stderr
    assert os.path.isfile(os.path.join(bag, 'metadata.yaml'))
    # Each node executable starts (its --help needs rclpy and the package), and the
    # launcher beside them runs a short graph from these executables.
    for name in EXECUTABLES[1:]:
        r = subprocess.run([str(lib / name), '--help'], cwd=str(tmp_path), env=run_env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and 'usage: %s' % name in r.stdout, (name, r.stdout, r.stderr)
    from rosmotor.graph.domains import child_env, lease
    held = lease()
    try:
        graph_bag = str(tmp_path / 'graph')
        r = subprocess.run([str(lib / 'rosmotor'), 'launch', '--quiet', '--duration', '0.2',
                            '--bag', graph_bag], cwd=str(tmp_path),
                           env=child_env(held.domain_id, run_env), capture_output=True,
                           text=True, timeout=120)
    finally:
        held.release()
    assert r.returncode == 0, r.stderr
    assert '200 ticks' in r.stdout
