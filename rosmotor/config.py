"""
Run configuration: the parameter schema, the paper.yaml loader, validation.

``config/paper.yaml`` is the single source of the scenario's values; this
module knows each parameter's type, meaning and rule, and is shared by the
nodes (declaration and on-set validation), the launcher and the reference
loop. No ROS imports here.
"""
import copy
import math
import os
from typing import Any, Callable, NamedTuple, Optional

import yaml

from rosmotor.errors import RosmotorError

# OBSERVERS (every registered observer, entry-point group ``rosmotor.observers``,
# rosmotor's own first), NODES and SCHEMA are worked out when first read, not at import:
# reading them discovers the plugins (see __getattr__ below).
WILDCARD = '/**'


def _registry():
    # Imported when first needed: importing the configuration loads no plugin.
    from rosmotor.observers import registry
    return registry


class ConfigError(RosmotorError, ValueError):
    """
    A configuration value or file is unusable; the message says which and why.
    """

    prefix = 'configuration error: '


class PluginError(ConfigError):
    """
    A run names an observer plugin that is installed but unusable; the line says why.

    Not the user's configuration at fault: printed without its prefix.
    """

    prefix = ''


def check_plugin(name):
    """
    Raise PluginError if ``name`` is an installed observer plugin that cannot be used.
    """
    if name not in _observers() and name in _registry().broken():
        raise PluginError(_registry().problem(name))


class Param(NamedTuple):
    """
    One node parameter: its kind, description and rule.

    ``check(value)`` returns None when the value is acceptable, else the rule
    it breaks. ``lo``/``hi`` become the descriptor's range.
    """

    kind: str            # float, int, str, float[], str[]
    description: str
    check: Optional[Callable[[Any], Optional[str]]] = None
    lo: Optional[float] = None
    hi: Optional[float] = None
    runtime: bool = False   # may change while the graph runs
    default: Any = None     # used where the parameters file does not set it (observers)


def _finite(v):
    return None if math.isfinite(v) else 'must be a finite number'


def _positive(v):
    return None if math.isfinite(v) and v > 0.0 else 'must be a finite number > 0'


def _nonneg(v):
    return None if math.isfinite(v) and v >= 0.0 else 'must be a finite number >= 0'


def _int_min(n):
    def check(v):
        return None if v >= n else 'must be an integer >= %d' % n
    check.rule = 'an integer >= %d' % n
    return check


def _choice(*names):
    def check(v):
        return None if v in names else 'must be one of: %s' % ', '.join(names)
    check.rule = 'one of: %s' % ', '.join(names)
    return check


def _dt(v):
    err = _positive(v)
    if err:
        return err
    if abs(v * 1e9 - round(v * 1e9)) > 1e-6 * v * 1e9:
        return 'must be a whole number of nanoseconds'
    return None


def require_observer(name, what='--observer'):
    """
    Raise unless ``name`` is a usable registered observer (``what`` names the request).
    """
    check_plugin(name)
    if name not in _observers():
        raise ConfigError('%s %s: %s' % (what, name, _registry().problem(name)))


def _observer_list(v):
    if not v:
        return 'must name at least one observer'
    for name in v:
        if name not in _observers():
            return _registry().problem(name)
    if len(set(v)) != len(v):
        return 'must not repeat an observer'
    return None


def parse_schedule(text):
    """
    Parse a swap schedule ``'t1:name, t2:name'`` into ``[(t1, name), ...]``.

    Raises
    ------
    ValueError
        If an entry is malformed, a time is negative or not increasing, or a
        name is not an observer.
    """
    out = []
    for item in filter(None, (s.strip() for s in text.split(','))):
        t, sep, name = item.partition(':')
        try:
            t = float(t)
        except ValueError:
            t = float('nan')
        if not sep or not math.isfinite(t) or t < 0.0:
            raise ValueError('entry %r must be TIME:OBSERVER with TIME >= 0' % item)
        name = name.strip()
        if name not in _observers():
            raise ValueError(_registry().problem(name))
        if out and t <= out[-1][0]:
            raise ValueError('times must increase (%g after %g)' % (t, out[-1][0]))
        out.append((t, name))
    return out


def _schedule(v):
    try:
        parse_schedule(v)
    except ValueError as e:
        return str(e)
    return None


# What each rule allows, for listings and parameter descriptors.
_finite.rule = 'a finite number'
_positive.rule = 'a finite number > 0'
_nonneg.rule = 'a finite number >= 0'
_dt.rule = 'a finite number > 0, a whole number of nanoseconds'
_observer_list.rule = 'registered observers, at least one, none twice'
_schedule.rule = "'TIME:OBSERVER, ...' with TIME >= 0 increasing"


def rule_text(node, name):
    """
    What ``node.name`` allows, in words (empty when any value of its kind is allowed).
    """
    spec = _schema()[node][name]
    check = spec.check
    if check is None:
        return ''
    if hasattr(check, 'rule'):
        return check.rule
    op = getattr(check, '__self__', None)     # an observer plugin's ObserverParam.check
    if op is None:
        return ''
    if op.kind == 'str':
        return 'one of: %s' % ', '.join(op.choices) if op.choices else ''
    bounds = []
    if op.lo is not None:
        bounds.append('%s %g' % ('>' if op.strict else '>=', op.lo))
    if op.hi is not None:
        bounds.append('<= %g' % op.hi)
    what = 'an integer' if op.kind == 'int' else 'a finite number'
    text = ' '.join([what] + [', '.join(bounds)] if bounds else [what])
    if op.kind == 'float[]':
        count = 'a list of %d numbers' % op.length if op.length is not None else 'a list'
        return '%s, each %s' % (count, text)
    return text


_INF = float('inf')
SHARED = {
    'dt': Param('float', 'control period [s]', _dt, 0.0, _INF),
    'duration': Param('float', 'simulated duration of the run [s]', _positive, 0.0, _INF),
    'substeps': Param('int', 'classic RK4 steps per control period', _int_min(1), 1, 1000000),
    'vartheta': Param('float', 'slope of the tanh friction model (known)', _positive, 0.0, _INF),
    'observers': Param('str[]', 'observer nodes that run (hot standby)', _observer_list),
}


def _node(shared, **own):
    d = {k: SHARED[k] for k in shared}
    d.update(own)
    return d


def _observer_param(op):
    """
    The schema entry of a parameter an observer plugin declares.
    """
    lo = op.lo if op.kind in ('float', 'int') and op.lo is not None else None
    hi = op.hi if op.hi is not None else (_INF if lo is not None else None)
    return Param(op.kind, op.description, op.check, lo, hi, op.runtime, op.default)


def _build_schema(observers):
    """
    ``{node: {name: Param}}`` of every node, the observers' from their plugins.
    """
    schema = {
        'sim_clock': _node(
            ('dt', 'duration', 'observers'),
            real_time_factor=Param('float', 'pace: simulated/wall seconds; 0 = as fast as '
                                   'possible', _nonneg, 0.0, _INF, runtime=True),
            recorder_window=Param('int', 'ticks the recorder may lag; 0 = do not wait for it',
                                  _int_min(0), 0, 1000000),
            stall_log=Param('float', 'wall seconds a tick may wait before the clock logs what it '
                            'waits for', _positive, 0.0, _INF, runtime=True)),
        'plant': _node(
            ('dt', 'substeps', 'vartheta'),
            theta1=Param('float', 'viscous friction coefficient', _nonneg, 0.0, _INF),
            theta2=Param('float', 'Coulomb friction coefficient', _nonneg, 0.0, _INF),
            x1_0=Param('float', 'initial position x1(0)', _finite),
            x2_0=Param('float', 'initial velocity x2(0)', _finite),
            noise_model=Param('str', 'measurement noise model: paper or gaussian',
                              _choice('paper', 'gaussian')),
            noise=Param('float', 'noise amplitude a (0: noise-free)', _nonneg, 0.0, _INF),
            seed=Param('int', 'seed of the noise generator', _int_min(0), 0, 2 ** 31 - 1)),
        'controller': _node(
            ('dt', 'vartheta', 'observers'),
            alpha1=Param('float', 'position gain alpha1', _positive, 0.0, _INF),
            alpha2=Param('float', 'velocity gain alpha2', _positive, 0.0, _INF),
            active_observer=Param('str', 'observer whose estimate the controller uses',
                                  _choice(*observers), runtime=True),
            swap_schedule=Param('str', "scheduled swaps 'TIME:OBSERVER, ...'", _schedule),
            reference=Param('str', 'reference profile: paper, constant or sines',
                            _choice('paper', 'constant', 'sines')),
            reference_value=Param('float', 'constant value, or offset of the sines', _finite),
            sines_amplitudes=Param('float[]', 'amplitudes of the sines', None),
            sines_frequencies=Param('float[]', 'angular frequencies of the sines [rad/s]', None)),
        'recorder': _node(
            ('dt', 'duration', 'observers'),
            bag=Param('str', 'output bag directory (must not exist)', None),
            run_file=Param('str', 'YAML run description to store in the bag (the launcher '
                           'writes it)', None),
            progress_file=Param('str', 'file the recorder keeps the last recorded tick in', None)),
    }
    for name in observers:
        schema[name] = _node(('dt', 'substeps', 'vartheta'), **{
            k: _observer_param(v) for k, v in _registry().get(name).parameters.items()})
    return schema


def __getattr__(name):
    # OBSERVERS, NODES and SCHEMA: the plugins are discovered when one is first read.
    if name in ('OBSERVERS', 'NODES', 'SCHEMA'):
        observers = _registry().names()
        schema = _build_schema(observers)
        globals().update(OBSERVERS=observers, SCHEMA=schema,
                         NODES=('sim_clock', 'plant') + observers + ('controller', 'recorder'))
        return globals()[name]
    raise AttributeError('module %r has no attribute %r' % (__name__, name))


def _schema():
    return globals().get('SCHEMA') or __getattr__('SCHEMA')


def _observers():
    return globals().get('OBSERVERS') or __getattr__('OBSERVERS')


def _nodes():
    return globals().get('NODES') or __getattr__('NODES')


def coerce(node, name, value):
    """
    Convert ``value`` to the kind of ``node.name``; raise ConfigError if it cannot.
    """
    spec = _schema()[node][name]
    what = '%s.%s' % (node, name)
    try:
        if spec.kind == 'float':
            if isinstance(value, bool) or isinstance(value, (list, tuple, dict)):
                raise TypeError
            return float(value)
        if spec.kind == 'int':
            if isinstance(value, bool):
                raise TypeError
            f = float(value)
            if not f.is_integer():
                raise TypeError
            return int(f)
        if spec.kind == 'str':
            if not isinstance(value, str):
                raise TypeError
            return value
        if spec.kind == 'float[]':
            if isinstance(value, str):
                value = yaml.safe_load(value) if value.strip().startswith('[') else \
                    value.split(',')
            if not isinstance(value, (list, tuple)) or any(isinstance(v, bool) for v in value):
                raise TypeError
            return [float(v) for v in value]
        if spec.kind == 'str[]':
            if isinstance(value, str):
                value = [s.strip() for s in value.strip('[]').split(',') if s.strip()]
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str)
                                                               for v in value):
                raise TypeError
            return list(value)
    except (TypeError, ValueError):
        pass
    raise ConfigError('%s: %r is not a %s' % (what, value, {
        'float': 'number', 'int': 'whole number', 'str': 'string',
        'float[]': 'list of numbers', 'str[]': 'list of names'}[spec.kind]))


def check_value(node, name, value):
    """
    Return None if ``value`` (already coerced) obeys the rule of ``node.name``.
    """
    check = _schema()[node][name].check
    return check(value) if check else None


def check_node(node, values):
    """
    Rules that involve several parameters of one node; None or the reason.
    """
    if node == 'controller':
        obs = values['observers']
        if values['active_observer'] not in obs:
            return 'controller.active_observer: %r is not among controller.observers (%s)' % (
                values['active_observer'], ', '.join(obs))
        for t, name in parse_schedule(values['swap_schedule']):
            if name not in obs:
                return 'controller.swap_schedule: %r is not among controller.observers' % name
        if values['reference'] == 'sines':
            a, w = values['sines_amplitudes'], values['sines_frequencies']
            if len(a) != len(w) or not all(math.isfinite(x) for x in a + w):
                return ('controller.sines_amplitudes/sines_frequencies: must be finite lists '
                        'of equal length')
    if node in ('sim_clock', 'recorder'):
        if round(values['duration'] / values['dt']) < 1:
            return '%s.duration: must be at least one control period dt' % node
    return None


def default_config_path():
    """
    Path of the packaged paper.yaml (source tree, then the installed share dir).
    """
    here = os.path.dirname(os.path.abspath(__file__))
    candidates = [os.path.join(here, '..', 'config', 'paper.yaml')]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(os.path.join(get_package_share_directory('rosmotor'),
                                       'config', 'paper.yaml'))
    except Exception:  # noqa: B902 - no ament index: fall through to the prefix
        pass
    import sys
    candidates.append(os.path.join(sys.prefix, 'share', 'rosmotor', 'config', 'paper.yaml'))
    for c in candidates:
        if os.path.isfile(c):
            return os.path.normpath(c)
    raise ConfigError('the packaged config/paper.yaml was not found (looked in: %s)'
                      % ', '.join(candidates))


def _read_yaml(path):
    if not os.path.exists(path):
        raise ConfigError('config file %s: no such file' % path)
    try:
        with open(path, encoding='utf-8') as f:
            doc = yaml.safe_load(f)
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError('config file %s: cannot be read (%s)' % (path, e))
    except yaml.YAMLError as e:
        raise ConfigError('config file %s: malformed YAML (%s)' % (path, str(e).replace(
            '\n', ' ')))
    if not isinstance(doc, dict):
        raise ConfigError('config file %s: expected a ROS 2 parameters file '
                          '(<node>: ros__parameters: ...)' % path)
    return doc


def _sections(doc, path):
    out = {}
    for key, body in doc.items():
        node = str(key).lstrip('/') if key != WILDCARD else WILDCARD
        if node in _registry().broken():
            continue    # an unusable plugin's section: refused only where a run uses it
        if node != WILDCARD and node not in _schema():
            raise ConfigError('config file %s: unknown node %r (known: %s)'
                              % (path, key, ', '.join(_nodes())))
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            raise ConfigError('config file %s: %s needs a ros__parameters mapping' % (path, key))
        out[node] = body['ros__parameters']
    return out


def load(path=None, overrides=(), base=None):
    """
    Load, merge and validate a run configuration.

    Parameters
    ----------
    path : str, optional
        A ROS 2 parameters file; keys missing from it keep the values of
        ``base`` (by default the packaged paper.yaml).
    overrides : iterable of (str, object)
        ``('node.name', value)`` pairs applied last (``--param``).
    base : dict, optional
        Configuration to start from instead of the packaged paper.yaml.

    Returns
    -------
    dict
        ``{node: {name: value}}`` for every node of :data:`SCHEMA`.

    Raises
    ------
    ConfigError
        Naming the file, node or parameter and the rule it breaks.
    """
    if base is None:
        base = {n: {} for n in _schema()}
        files = [default_config_path()]
    else:
        base = {n: dict(v) for n, v in base.items()}
        base.update({n: {} for n in _schema() if n not in base})
        files = []
    if path is not None:
        files.append(path)
    cfg = base
    for f in files:
        sections = _sections(_read_yaml(f), f)
        shared = sections.pop(WILDCARD, {})
        for key in shared:
            if key != 'use_sim_time' and not any(key in s for s in _schema().values()):
                raise ConfigError('config file %s: unknown parameter /**.%s' % (f, key))
        for node, spec in _schema().items():
            for key, value in shared.items():
                if key in spec:
                    cfg[node][key] = coerce(node, key, value)
            for key, value in sections.get(node, {}).items():
                if key == 'use_sim_time':
                    continue
                if key not in spec:
                    raise ConfigError('config file %s: unknown parameter %s.%s (%s has: %s)'
                                      % (f, node, key, node, ', '.join(spec)))
                cfg[node][key] = coerce(node, key, value)
    _fill_defaults(cfg)
    for item, value in overrides:
        node, _, name = item.partition('.')
        node = node.lstrip('/')
        check_plugin(node)
        if node not in _schema():
            raise ConfigError('--param %s: unknown parameter, no node %r (NODE.NAME with NODE '
                              'one of %s)' % (item, node, ', '.join(_nodes())))
        if name not in _schema()[node]:
            raise ConfigError('--param %s: unknown parameter, %s has no %r (its parameters: %s)'
                              % (item, node, name, ', '.join(_schema()[node])))
        cfg[node][name] = coerce(node, name, value)
        if name in SHARED:
            # A shared value (dt, duration, ...) means one thing for the whole graph.
            for other, spec in _schema().items():
                if name in spec:
                    cfg[other][name] = copy.deepcopy(cfg[node][name])
    validate(cfg)
    return cfg


def _fill_defaults(cfg):
    """
    Give an observer the values its plugin declares where no file set them.

    A parameters file (or a bag recorded before a plugin was installed) need not
    have a section for every registered observer.
    """
    for node in _observers():
        section = cfg[node]
        for name, spec in _schema()[node].items():
            if name in section:
                continue
            if name in SHARED:
                owner = next(n for n in ('plant', 'sim_clock') if name in cfg[n])
                section[name] = copy.deepcopy(cfg[owner][name])
            elif spec.default is not None:
                section[name] = copy.deepcopy(spec.default)


def with_observer(path, overrides, observer, base=None):
    """
    ``overrides`` plus what makes ``observer`` the active one.

    It is added to ``controller.observers`` (after those already running) when
    the configuration does not run it yet.
    """
    overrides = list(overrides)
    given = [v for k, v in overrides if k.lstrip('/') == 'controller.observers']
    if given:
        running = coerce('controller', 'observers', given[-1])
    else:
        # Not from ``overrides``: those may be valid only once the observer runs.
        running = list(load(path, base=base)['controller']['observers'])
    if observer not in running:
        overrides.append(('controller.observers', running + [observer]))
    return overrides + [('controller.active_observer', observer)]


def validate(cfg):
    """
    Check every value and every cross-parameter rule; raise ConfigError on the first.

    An unusable observer plugin the run names is reported first, as what it is.
    """
    _check_named_observers(cfg)
    for node, spec in _schema().items():
        for name in spec:
            if name not in cfg[node]:
                raise ConfigError('%s.%s: missing from the configuration' % (node, name))
            err = check_value(node, name, cfg[node][name])
            if err:
                raise ConfigError('%s.%s = %r: %s' % (node, name, cfg[node][name], err))
        err = check_node(node, cfg[node])
        if err:
            raise ConfigError(err)
    for name in SHARED:
        values = {repr(cfg[n][name]) for n in _schema() if name in _schema()[n]}
        if len(values) > 1:
            raise ConfigError('%s differs between nodes (%s): it must be one value for the '
                              'whole graph' % (name, ', '.join(sorted(values))))


def _check_named_observers(cfg):
    for node, spec in _schema().items():
        if isinstance(cfg[node].get('observers'), list):
            for name in cfg[node]['observers']:
                check_plugin(name)
    ctrl = cfg['controller']
    check_plugin(ctrl.get('active_observer'))
    text = ctrl.get('swap_schedule')
    for item in text.split(',') if isinstance(text, str) else ():
        check_plugin(item.partition(':')[2].strip())


def parse_override(text):
    """
    Split ``NODE.NAME=VALUE`` into ``('NODE.NAME', value)`` (value parsed as YAML).
    """
    key, sep, raw = text.partition('=')
    if not sep or '.' not in key:
        raise ConfigError('--param %s: expected NODE.NAME=VALUE' % text)
    try:
        value = yaml.safe_load(raw) if raw.strip() else raw
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


class _NoAliasDumper(yaml.SafeDumper):
    # rcl's params-file parser refuses YAML aliases; a shared list must be written out.
    def ignore_aliases(self, data):
        return True


def dump_yaml(obj, **kwargs):
    """
    ``yaml.safe_dump`` without anchors or aliases (rcl cannot read them).
    """
    return yaml.dump(obj, Dumper=_NoAliasDumper, sort_keys=False, **kwargs)


def to_params_yaml(cfg):
    """
    Render a configuration as a ROS 2 parameters file, one section per node.
    """
    doc = {}
    for node in _nodes():
        params = {'use_sim_time': True}
        params.update(cfg[node])
        doc[node] = {'ros__parameters': params}
    return dump_yaml(doc, default_flow_style=None)


def ticks(cfg):
    """
    Number of ticks N = round(duration / dt).
    """
    c = cfg['sim_clock']
    return int(round(c['duration'] / c['dt']))


def run_nodes(cfg: dict) -> list:
    """
    The nodes of one graph run: clock, plant, the observers it runs, controller, recorder.
    """
    return ['sim_clock', 'plant'] + list(cfg['controller']['observers']) + \
        ['controller', 'recorder']


def parse_nodes(text: str, cfg: dict) -> list:
    """
    The nodes of ``--nodes A,B,...``, in graph order.

    Raises
    ------
    ConfigError
        In one line naming the first name that is not a node of this run.
    """
    every = run_nodes(cfg)
    names = [n.strip() for n in text.split(',')]
    for n in names:
        if n not in every:
            why = ('an empty name' if not n else 'no node %r in this run' % n)
            raise ConfigError('--nodes %s: %s (its nodes: %s)' % (text, why, ','.join(every)))
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError('--nodes %s: %s named twice' % (text, dup[0]))
    return [n for n in every if n in names]
