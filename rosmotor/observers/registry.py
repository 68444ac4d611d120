"""
The registry of observer plugins: the entry-point group ``rosmotor.observers``.

Entry name = node name (``NAME_observer``); the value is the observer class. Any
installed distribution can add one, with no edit to rosmotor.

A plugin that cannot be used is kept out of the registry and listed as broken,
with the one line that says why: its entry point fails to import, it declares
a parameter whose default breaks its own rule, or it claims a name or a label
that another distribution claims too (rosmotor's own included). Only a run
that names it is refused; every other run goes on as if it were not installed.
"""
from importlib import metadata
import math
from typing import Any, Dict, List, Optional, Tuple, Type
import zlib

from rosmotor.observers.base import Observer, ObserverError, ObserverParam

GROUP = 'rosmotor.observers'
#: The distribution of rosmotor's own observers.
OWN = 'rosmotor'
_KINDS = ('float', 'int', 'str', 'float[]')
_LOADED: Optional[Dict[str, Type[Observer]]] = None
_BROKEN: Dict[str, str] = {}


def _dist(ep: metadata.EntryPoint) -> str:
    """
    The name of the distribution that declares entry point ``ep``.
    """
    dist = getattr(ep, 'dist', None)
    name = getattr(dist, 'name', None) if dist is not None else None
    return name or 'an unnamed distribution (%s)' % ep.value


def _oneline(text: Any) -> str:
    return ' '.join(str(text).split())


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _declaration_error(op: ObserverParam) -> Optional[str]:
    """
    None if an ObserverParam is well formed and its default obeys its own rule, else why.
    """
    if op.kind not in _KINDS:
        return 'kind %r is not one of %s' % (op.kind, ', '.join(_KINDS))
    for bound in ('lo', 'hi'):
        v = getattr(op, bound)
        if v is not None and (not _is_number(v) or math.isnan(v)):
            return '%s = %r is not a number' % (bound, v)
    if op.lo is not None and op.hi is not None and op.lo > op.hi:
        return 'lo = %r is above hi = %r' % (op.lo, op.hi)
    if op.kind == 'str' and op.choices is not None and (
            isinstance(op.choices, str) or not all(isinstance(c, str) for c in op.choices)):
        return 'choices must be a tuple of strings'
    if op.length is not None and (not isinstance(op.length, int) or op.length < 0):
        return 'length = %r is not a whole number >= 0' % (op.length,)
    d = op.default
    if op.kind == 'float':
        ok = _is_number(d)
    elif op.kind == 'int':
        ok = isinstance(d, int) and not isinstance(d, bool)
    elif op.kind == 'str':
        ok = isinstance(d, str)
    else:
        ok = isinstance(d, (list, tuple)) and all(_is_number(v) for v in d)
    if not ok:
        return 'its default %r is not a %s' % (d, {
            'float': 'number', 'int': 'whole number', 'str': 'string',
            'float[]': 'list of numbers'}[op.kind])
    try:
        err = op.check(list(d) if op.kind == 'float[]' else d)
    except Exception as e:  # noqa: B902 - a plugin's own rule may fail on anything
        return 'its rule cannot be checked (%s: %s)' % (type(e).__name__, e)
    return None if err is None else 'its default %r breaks its own rule: %s' % (d, err)


def _check_class(cls: Any, value: str) -> Optional[str]:
    """
    None if ``cls`` (loaded from entry point value ``value``) is a usable observer, else why.
    """
    if not (isinstance(cls, type) and issubclass(cls, Observer)):
        return '%s is not a rosmotor.observers.base.Observer' % value
    params = cls.parameters
    if not isinstance(params, dict):
        return 'its parameters are not a dict of ObserverParam'
    for pname, op in params.items():
        if not (isinstance(pname, str) and hasattr(op, '_fields') and hasattr(op, 'check')):
            return 'parameter %r is not an ObserverParam' % (pname,)
        err = _declaration_error(op)
        if err:
            return 'parameter %s: %s' % (pname, err)
    if cls.label is not None and not isinstance(cls.label, str):
        return 'its label %r is not a string' % (cls.label,)
    return None


def _load() -> Dict[str, Type[Observer]]:
    global _LOADED
    if _LOADED is not None:
        return _LOADED
    claims: Dict[str, List[metadata.EntryPoint]] = {}
    for ep in metadata.entry_points(group=GROUP):
        claims.setdefault(ep.name, []).append(ep)
    found, dists = {}, {}
    for name, eps in claims.items():
        where = ['%s (%s)' % (_dist(ep), ep.value) for ep in eps]
        if len(eps) > 1:
            # Which one a run gets must never depend on the order of sys.path.
            _BROKEN[name] = ('observer %s is registered by %d distributions: %s; uninstall '
                             'all but one' % (name, len(eps), ' and '.join(where)))
            continue
        ep = eps[0]
        what = 'observer plugin %s (entry point %s = %s, from %s)' % (
            name, name, ep.value, _dist(ep))
        try:
            cls = ep.load()
        except Exception as e:  # noqa: B902 - a broken plugin must not break the others
            _BROKEN[name] = '%s cannot be imported: %s: %s' % (what, type(e).__name__,
                                                               _oneline(e))
            continue
        err = _check_class(cls, ep.value)
        if err:
            _BROKEN[name] = '%s is unusable: %s' % (what, err)
            continue
        cls.name = name
        found[name] = cls
        dists[name] = _dist(ep)
    ordered = sorted(found.items(), key=lambda item: (dists[item[0]] != OWN, item[1].order,
                                                      item[0]))
    # A label names an observer in every report: two observers under one label would be
    # told apart by nobody. rosmotor's own keep theirs; plugins that share one lose it.
    by_label: Dict[str, List[str]] = {}
    for name, cls in ordered:
        by_label.setdefault(cls.label or name, []).append(name)
    for text, holders in by_label.items():
        own = [n for n in holders if dists[n] == OWN]
        for name in holders:
            if len(holders) == 1 or name in own:
                continue
            other = next(n for n in (own or holders) if n != name)
            _BROKEN[name] = ('observer plugin %s (from %s) declares the label %r, which '
                             'observer %s (from %s) already has; labels must be unique'
                             % (name, dists[name], text, other, dists[other]))
    _LOADED = {n: cls for n, cls in sorted(ordered, key=lambda item: (item[1].order, item[0]))
               if n not in _BROKEN}
    return _LOADED


def names() -> Tuple[str, ...]:
    """
    The registered observers' node names, rosmotor's own first.
    """
    return tuple(_load())


def broken() -> Dict[str, str]:
    """
    ``{name: why}`` of the installed observer plugins that cannot be used.
    """
    _load()
    return dict(_BROKEN)


def problem(name: str) -> Optional[str]:
    """
    None if ``name`` is a usable registered observer, else the one line that says why not.
    """
    classes = _load()
    if name in classes:
        return None
    if name in _BROKEN:
        return _BROKEN[name]
    line = 'unknown observer %r (registered: %s' % (name, ', '.join(classes))
    if _BROKEN:
        line += '; broken: %s' % ', '.join(sorted(_BROKEN))
    return line + ')'


def get(name: str) -> Type[Observer]:
    """
    The observer class registered as ``name``.

    Raises
    ------
    ObserverError
        If no such observer is registered, or it is installed but unusable.
    """
    err = problem(name)
    if err:
        raise ObserverError(err)
    return _load()[name]


def label(name: str) -> str:
    """
    The short label of an observer for reports (its name if it declares none).
    """
    try:
        return get(name).label or name
    except ObserverError:
        return name


# Colours of observers that declare none, in registry order.
_PALETTE = ('#ff7f0e', '#8c564b', '#e377c2', '#7f7f7f', '#bcbd22', '#17becf')


def colour(name: str) -> str:
    """
    The colour of an observer in figures.
    """
    try:
        cls = get(name)
    except ObserverError:
        # Not installed here (a bag of a colleague's plugin): a colour of the palette, the
        # same one for that name every time.
        return _PALETTE[zlib.crc32(name.encode('utf-8')) % len(_PALETTE)]
    if cls.colour:
        return cls.colour
    plain = [n for n in names() if not get(n).colour]
    return _PALETTE[plain.index(name) % len(_PALETTE)]


def by_label(text: str) -> Optional[str]:
    """
    The node name of the registered observer labelled ``text`` (e.g. "I&I"), or None.
    """
    return next((n for n in names() if get(n).label == text), None)


def in_paper() -> Tuple[str, ...]:
    """
    The observers ``rosmotor paper`` runs: those that declare ``paper = True``.
    """
    return tuple(n for n in names() if get(n).paper)


def make(name: str, c: Dict[str, Any]) -> Observer:
    """
    A new observer ``name`` built from its node configuration ``c``.
    """
    return get(name)(c)
