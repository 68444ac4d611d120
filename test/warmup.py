"""
Warm the test run's compiled cache once, before the first test (test/conftest.py).

Runs the commands whose compiled code most tests load, two at a time (one per
core): the reference loop with the default observers and with the EKF, a composed
graph with every built-in observer (each node's step), and a sweep (the batch).
A cold compile then happens once per run here, not in a node process that a test
is timing, and never twice at once in two workers. Prints what it ran and how long
each took.
"""
import os
import subprocess
import sys
import tempfile
import time

BIN = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
SHORT = ['--duration', '0.02', '--quiet']


def _commands(tmp):
    # Two lists, one per core, of about equal compile time.
    bag = lambda name: ['--bag', os.path.join(tmp, name)]    # noqa: E731
    return [
        [['reference'] + SHORT + bag('ref'),
         ['reference', '--param', 'controller.reference=sines'] + SHORT + bag('ref-sines'),
         ['sweep', '--param', 'ii_observer.k1', '--values', '1,2', '--out',
          os.path.join(tmp, 'sweep'), '--jobs', '1'] + SHORT],
        [['launch', '--composed', '--observer', 'ekf_observer'] + SHORT + bag('composed'),
         ['reference', '--observer', 'ekf_observer'] + SHORT + bag('ref-ekf')],
    ]


def _run_list(cmds, env):
    # The commands of one list, in order.
    done = []
    for args in cmds:
        t0 = time.monotonic()
        r = subprocess.run([BIN] + args, env=env, capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            raise SystemExit('warm-up: rosmotor %s failed (%d):\n%s%s'
                             % (' '.join(args), r.returncode, r.stdout, r.stderr))
        done.append((' '.join(args[:3]), time.monotonic() - t0))
    return done


def main():
    from concurrent.futures import ThreadPoolExecutor
    from rosmotor.graph.domains import child_env, lease
    held = lease()
    env = child_env(held.domain_id)
    try:
        with tempfile.TemporaryDirectory(prefix='rosmotor-warmup-') as tmp:
            lists = _commands(tmp)
            with ThreadPoolExecutor(len(lists)) as ex:
                results = list(ex.map(lambda cmds: _run_list(cmds, env), lists))
    finally:
        held.release()
    for what, s in (x for r in results for x in r):
        print('warm-up: rosmotor %s: %.1f s' % (what, s))
    return 0


if __name__ == '__main__':
    sys.exit(main())
