"""
Throw-away observer plugins: each a distribution of its own, pip-installed into a directory.

Only the child processes that get the directory on PYTHONPATH see a plugin;
rosmotor and its environment are not touched.
"""
import os
import subprocess
import sys
import textwrap

SETUP = '''
from setuptools import setup
setup(name={dist!r}, version='0.1.0', packages=[{pkg!r}], zip_safe=True,
      entry_points={{'rosmotor.observers': {entries!r}}})
'''

# A working observer (a Luenberger observer with fixed nominal friction); each plugin
# below changes one thing of it.
OBSERVER = '''
from rosmotor.core.integrate import rk4_of
from rosmotor.observers.base import Observer, ObserverParam


def lu_f(t, x, u, p):
    l1, l2 = p
    e = u[0] - x[0]
    return (x[1] + l1 * e, -0.3 * x[1] + u[1] + l2 * e)


_rk4 = rk4_of(lu_f)


def lu_advance(x, p, t0, y_prev, u_prev, x2_prev, dt, substeps):
    _rk4(t0, x, (y_prev, u_prev), p, dt, substeps)


def lu_output(k, x, p, y, est):
    est[0], est[1], est[2], est[3] = x[0], x[1], 0.3, 0.8


class LuObserver(Observer):
    label = {label!r}
    states = ('xh1', 'xh2')
    parameters = {{
        'l1': ObserverParam('float', {l1!r}, 'position gain', lo=0.0, strict=True),
        'l2': ObserverParam('float', 400.0, 'velocity gain', lo=0.0, strict=True),
        {extra}
    }}
    advance_state = staticmethod(lu_advance)
    output = staticmethod(lu_output)

    def params(self, c):
        return (float(c['l1']), float(c['l2']))

    def initial(self, c):
        return (0.0, 0.0)
'''


def write_plugin(root, dist, entries, label='LU', l1=40.0, extra='', body=None):
    """
    Write the source of a plugin distribution ``dist`` under ``root``; returns its directory.

    ``entries`` are its ``rosmotor.observers`` entry points (``'name = module:Class'``,
    with the module relative to the package); ``body`` replaces the observer module.
    """
    pkg = dist.replace('-', '_')
    src = os.path.join(root, dist)
    os.makedirs(os.path.join(src, pkg))
    with open(os.path.join(src, 'setup.py'), 'w') as f:
        f.write(SETUP.format(dist=dist, pkg=pkg, entries=[
            e.replace('= ', '= %s.' % pkg, 1) for e in entries]))
    open(os.path.join(src, pkg, '__init__.py'), 'w').close()
    with open(os.path.join(src, pkg, 'obs.py'), 'w') as f:
        f.write(textwrap.dedent(body) if body is not None else
                OBSERVER.format(label=label, l1=l1, extra=extra))
    return src


def install(sources, target):
    """
    pip-install the plugin sources, each into ``target/<its name>``, all at once.

    Returns ``{name: site directory}``.
    """
    procs = {}
    for src in sources:
        site = os.path.join(target, os.path.basename(src))
        procs[site] = subprocess.Popen(
            [sys.executable, '-m', 'pip', 'install', '-q', '--no-deps', '--no-build-isolation',
             '--disable-pip-version-check', '--target', site, src],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = {}
    for site, p in procs.items():
        text, _ = p.communicate(timeout=300)
        assert p.returncode == 0, text
        out[os.path.basename(site)] = site
    return out


def one_plugin(tmp_path_factory, dist, entry, body):
    """
    Write and install the one-module plugin ``dist`` (entry point ``entry``, source ``body``).

    Returns the environment entries that let a child process see it (``PYTHONPATH``).
    """
    src = write_plugin(str(tmp_path_factory.mktemp(dist + '-src')), dist, [entry], body=body)
    return {'PYTHONPATH': install([src], str(tmp_path_factory.mktemp(dist)))[dist]}
