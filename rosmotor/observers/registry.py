"""
The registry of observer plugins: the entry-point group ``rosmotor.observers``.

Entry name = node name (``NAME_observer``); the value is the observer class. Any
installed distribution can add one, with no edit to rosmotor.
"""
from importlib import metadata

from rosmotor.observers.base import Observer, ObserverError

GROUP = 'rosmotor.observers'
_LOADED = None
_BROKEN = {}


def _load():
    global _LOADED
    if _LOADED is not None:
        return _LOADED
    found = {}
    for ep in metadata.entry_points(group=GROUP):
        if ep.name in found or ep.name in _BROKEN:
            continue    # the first installed distribution wins, as with console scripts
        try:
            cls = ep.load()
        except Exception as e:  # noqa: B902 - a broken plugin must not break the others
            _BROKEN[ep.name] = '%s: %s' % (type(e).__name__, e)
            continue
        if not (isinstance(cls, type) and issubclass(cls, Observer)):
            _BROKEN[ep.name] = '%s is not a rosmotor.observers.base.Observer' % ep.value
            continue
        cls.name = ep.name
        found[ep.name] = cls
    _LOADED = dict(sorted(found.items(), key=lambda item: (item[1].order, item[0])))
    return _LOADED


def names():
    """
    The registered observers' node names, rosmotor's own first.
    """
    return tuple(_load())


def get(name):
    """
    The observer class registered as ``name``.

    Raises
    ------
    ObserverError
        If no such observer is registered, or it cannot be loaded.
    """
    classes = _load()
    if name in classes:
        return classes[name]
    if name in _BROKEN:
        raise ObserverError('observer %s cannot be loaded (%s)' % (name, _BROKEN[name]))
    raise ObserverError('unknown observer %r (registered: %s)' % (name, ', '.join(classes)))


def label(name):
    """
    The short label of an observer for reports (its name if it declares none).
    """
    try:
        return get(name).label or name
    except ObserverError:
        return name


# Colours of observers that declare none, in registry order.
_PALETTE = ('#ff7f0e', '#8c564b', '#e377c2', '#7f7f7f', '#bcbd22', '#17becf')


def colour(name):
    """
    The colour of an observer in figures.
    """
    try:
        cls = get(name)
    except ObserverError:
        return 'k'
    if cls.colour:
        return cls.colour
    plain = [n for n in names() if not get(n).colour]
    return _PALETTE[plain.index(name) % len(_PALETTE)]


def by_label(text):
    """
    The node name of the registered observer labelled ``text`` (e.g. "I&I"), or None.
    """
    return next((n for n in names() if get(n).label == text), None)


def in_paper():
    """
    The observers ``rosmotor paper`` runs: those that declare ``paper = True``.
    """
    return tuple(n for n in names() if get(n).paper)


def make(name, c):
    """
    A new observer ``name`` built from its node configuration ``c``.
    """
    return get(name)(c)
