"""
The graph split across two hosts (:mod:`rosmotor.bench.netns`) against the same graph on one.

Host robot runs the clock, the plant and the recorder, host desk the observers and the
controller, one ``rosmotor launch --nodes ... --peers OTHER`` each, one process per node,
as on a robot and a desk machine. On one host the same node processes run from one
``rosmotor launch``. The steady tick rate is taken from the ticks the recorder's launcher
reports, after the first tenth of the run (start-up and discovery excluded).
"""
import os
import shutil
import subprocess
import tempfile
import time
from typing import Dict, List, Sequence, Tuple

from rosmotor.bench import procs
from rosmotor.bench.netns import NetnsUnavailable, two_hosts
from rosmotor.graph import processes

ROBOT = 'sim_clock,plant,recorder'
DESK = 'ii_observer,sm_observer,controller'
RUN_TIMEOUT_S = 300.0


def _run(ps: Sequence['subprocess.Popen[str]'], what: str, n: int) -> float:
    """
    Wait for the launches ``ps`` (the first records the bag); its steady ticks/s.
    """
    from rosmotor.bench.graph import steady_rate
    from rosmotor.graph.domains import active_runs
    deadline = time.monotonic() + RUN_TIMEOUT_S
    samples: List[Tuple[float, int]] = []
    try:
        while any(p.poll() is None for p in ps):
            if time.monotonic() > deadline:
                raise procs.BenchError('%s: did not finish within %.0f s' % (what, RUN_TIMEOUT_S))
            # The launcher that runs the recorder says how many ticks are in the bag.
            ticks = [t for pid, _, _, t in active_runs() if pid == ps[0].pid]
            if ticks:
                samples.append((time.monotonic(), ticks[0]))
            time.sleep(0.1)
        samples.append((time.monotonic(), n))
    finally:
        for p in ps:
            if p.poll() is None:
                os.killpg(p.pid, 9)
                p.wait(10)
    for p in ps:
        out, err = p.communicate()
        if p.returncode != 0:
            last = (err or out).strip()[-400:]
            raise procs.BenchError('%s: exit code %d: %s' % (what, p.returncode, last))
    return steady_rate(samples, n)


def _popen(cmd: List[str], env: dict) -> 'subprocess.Popen[str]':
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def measure(duration: float) -> Dict[str, object]:
    """
    Steady ticks/s of the split graph over a veth pair and of the same graph on one host.

    Returns
    -------
    dict
        ``duration``, ``one_host`` and ``two_hosts`` (ticks/s), or ``skipped`` (why)
        in place of ``two_hosts`` where network namespaces cannot be made.
    """
    from rosmotor import config as config_mod
    n = int(round(duration / config_mod.load()['sim_clock']['dt']))
    base = [processes.rosmotor_exe(), 'launch', '--duration', '%g' % duration, '--quiet',
            '--observer', 'ii_observer']
    out: Dict[str, object] = {'duration': duration}
    tmp = tempfile.mkdtemp(prefix='rosmotor-bench-')
    try:
        with procs.leased_env() as (env, _):
            p = _popen(base + ['--bag', os.path.join(tmp, 'one')], env)
            out['one_host'] = _run([p], 'one host', n)
            try:
                with two_hosts() as (robot, desk):
                    a = robot.popen(base + ['--nodes', ROBOT, '--peers', desk.address,
                                            '--bag', os.path.join(tmp, 'two')], env)
                    b = desk.popen(base + ['--nodes', DESK, '--peers', robot.address], env)
                    out['two_hosts'] = _run([a, b], 'two hosts', n)
            except NetnsUnavailable as e:
                out['skipped'] = str(e)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
