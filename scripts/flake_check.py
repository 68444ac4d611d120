"""
The tests given, run N times in a row while one busy loop per core loads the machine.

A test whose verdict depends on how fast the machine is shows here: it passes on a
quiet machine and fails under load. Prints, for every test, how many of the runs it
passed, and exits 0 only if every test passed every run.
"""
import argparse
import os
import signal
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET

BUSY = 'while True:\n    pass\n'


def _outcomes(junit):
    """``{test id: outcome}`` of one pytest run's JUnit XML file."""
    out = {}
    try:
        root = ET.parse(junit).getroot()
    except (OSError, ET.ParseError):
        return out
    for case in root.iter('testcase'):
        name = '%s::%s' % (case.get('classname', ''), case.get('name', ''))
        tags = {child.tag for child in case}
        if 'skipped' in tags:
            out[name] = 'skipped'
        elif tags & {'failure', 'error'}:
            out[name] = 'failed'
        else:
            out[name] = out.get(name, 'passed')
    return out


def _stop(signum, frame):
    raise SystemExit(128 + signum)


def main(argv=None):
    signal.signal(signal.SIGTERM, _stop)    # the busy loops and the runs' files go too
    p = argparse.ArgumentParser(prog='scripts/flake-check', description=__doc__.strip())
    p.add_argument('-n', '--runs', type=int, default=10, help='runs of the tests (default 10)')
    p.add_argument('tests', nargs='+', metavar='TEST', help='pytest node ids or files')
    a = p.parse_args(argv)
    if a.runs < 1:
        p.error('--runs must be at least 1')
    cores = os.cpu_count() or 1
    passed, seen, failed_runs = {}, {}, []
    busy = []
    with tempfile.TemporaryDirectory(prefix='flake-check-') as tmp:
        # One compiled cache for every run, warmed once before the load starts.
        env = dict(os.environ, ROSMOTOR_CACHE_DIR=os.path.join(tmp, 'cache'),
                   ROSMOTOR_TEST_WARMUP='0')
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        subprocess.run([sys.executable, os.path.join(root, 'test', 'warmup.py')], env=env,
                       check=True, timeout=900)
        # The loops end with this process, however it ends (SIGKILL included).
        from rosmotor.nodes.env import die_with_parent
        busy = [subprocess.Popen([sys.executable, '-c', BUSY], stdin=subprocess.DEVNULL,
                                 preexec_fn=lambda: die_with_parent(signal.SIGKILL))
                for _ in range(cores)]
        try:
            for i in range(a.runs):
                junit = os.path.join(tmp, 'run%d.xml' % i)
                cmd = [sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                       '-p', 'no:xdist', '--junitxml', junit] + a.tests
                r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True, timeout=7200, env=env)
                outcomes = _outcomes(junit)
                if r.returncode != 0:
                    failed_runs.append(i + 1)
                    tail = '\n'.join(r.stdout.splitlines()[-40:])
                    print('flake-check: run %d of %d failed (exit %d); its last lines:\n%s'
                          % (i + 1, a.runs, r.returncode, tail), flush=True)
                for name, outcome in outcomes.items():
                    seen[name] = seen.get(name, 0) + (outcome != 'skipped')
                    passed[name] = passed.get(name, 0) + (outcome == 'passed')
                print('flake-check: run %d of %d: %d passed, %d failed, %d skipped'
                      % (i + 1, a.runs, sum(o == 'passed' for o in outcomes.values()),
                         sum(o == 'failed' for o in outcomes.values()),
                         sum(o == 'skipped' for o in outcomes.values())), flush=True)
        finally:
            for b in busy:
                b.kill()
                b.wait()
    print('flake-check: under %d busy loop(s), one per core:' % cores)
    for name in sorted(seen):
        print('  %s: passed %d of %d' % (name, passed[name], a.runs))
    if not seen:
        print('flake-check: no test ran')
        return 1
    bad = [n for n in seen if passed[n] != a.runs]
    print('flake-check: %d of %d test(s) passed every run' % (len(seen) - len(bad), len(seen)))
    return 1 if bad or failed_runs else 0


if __name__ == '__main__':
    sys.exit(main())
