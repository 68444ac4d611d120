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
from rosmotor.core.integrate import rk4
from rosmotor.core.loop import check_finite
from rosmotor.observers.base import Observer, ObserverParam


def lu_f(t, x, u, p):
    l1, l2 = p
    e = u[0] - x[0]
    return (x[1] + l1 * e, -0.3 * x[1] + u[1] + l2 * e)


class LuObserver(Observer):
    label = {label!r}
    states = ('xh1', 'xh2')
    parameters = {{
        'l1': ObserverParam('float', {l1!r}, 'position gain', lo=0.0, strict=True),
        'l2': ObserverParam('float', 400.0, 'velocity gain', lo=0.0, strict=True),
        {extra}
    }}

    def __init__(self, c):
        super().__init__(c)
        self.p = (c['l1'], c['l2'])
        self.x = (0.0, 0.0)

    def advance(self, y_prev, u_prev, x2_prev=None):
        self.x = rk4(lu_f, self.k * self.dt, self.x, (y_prev, u_prev), self.p, self.dt,
                     self.substeps)
        self.k += 1
        check_finite(self.name, self.k, self.states, self.x, self.dt)
        return self.k

    def estimate(self, y):
        return self.x[0], self.x[1], 0.3, 0.8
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
