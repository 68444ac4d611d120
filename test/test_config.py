"""
Run configuration: the paper scenario's values, and every bad value refused by name.

Each refusal is checked through the Python API (ConfigError naming the
parameter and the rule) and through ``rosmotor reference`` (non-zero exit, one
line on stderr naming the parameter, no traceback, no bag written).
"""
import math
import os
import subprocess
import sys

import pytest

from rosmotor import config
from rosmotor.config import ConfigError

# (override key, value, text naming the parameter, text of the rule)
BAD_VALUES = [
    ('ii_observer.k1', -1, 'ii_observer.k1', 'must be a finite number > 0'),
    ('ii_observer.k1', 0, 'ii_observer.k1', 'must be a finite number > 0'),
    ('plant.theta1', float('nan'), 'plant.theta1', 'must be a finite number'),
    ('plant.theta2', float('inf'), 'plant.theta2', 'must be a finite number'),
    ('sm_observer.c1', 0, 'sm_observer.c1', 'must be a finite number > 0'),
    ('sm_observer.c2', -25, 'sm_observer.c2', 'must be a finite number > 0'),
    ('sim_clock.dt', 0, 'sim_clock.dt', 'must be a finite number > 0'),
    ('sim_clock.dt', -1e-3, 'sim_clock.dt', 'must be a finite number > 0'),
    ('sim_clock.dt', 1.5e-10, 'sim_clock.dt', 'whole number of nanoseconds'),
    ('sim_clock.duration', 0, 'sim_clock.duration', 'must be a finite number > 0'),
    ('sim_clock.duration', -2.0, 'sim_clock.duration', 'must be a finite number > 0'),
    ('sim_clock.duration', 1e-4, 'sim_clock.duration', 'at least one control period'),
    ('plant.substeps', 0, 'plant.substeps', 'must be an integer >= 1'),
    ('ii_observer.substeps', -3, '.substeps', 'must be an integer >= 1'),
    ('controller.active_observer', 'kalman_observer', 'controller.active_observer',
     'must be one of: ii_observer, sm_observer'),
    ('controller.observers', ['ii_observer', 'kalman_observer'], '.observers',
     'unknown observer'),
    ('controller.swap_schedule', '0.5:kalman_observer', 'controller.swap_schedule',
     'unknown observer'),
    ('controller.swap_schedule', '2.0:sm_observer, 1.0:ii_observer',
     'controller.swap_schedule', 'times must increase'),
    ('plant.noise', -3e-4, 'plant.noise', 'must be a finite number >= 0'),
    ('plant.seed', -1, 'plant.seed', 'must be an integer >= 0'),
    ('plant.noise_model', 'pink', 'plant.noise_model', 'must be one of: paper, gaussian'),
    ('sm_observer.theta_bar', [0.2], 'sm_observer.theta_bar', 'must be a list of 2 numbers'),
    ('sm_observer.gamma_0', [500.0, -1.0], 'sm_observer.gamma_0', 'finite number > 0'),
    ('sm_observer.velocity_sign_source', 'guess', 'sm_observer.velocity_sign_source',
     'must be one of: true_state, estimate'),
    ('plant.bogus', 1.0, 'plant.bogus', 'unknown parameter'),
    ('observer.k1', 1.0, 'observer.k1', 'unknown parameter'),
    ('plant.theta1', 'abc', 'plant.theta1', 'is not a number'),
    ('plant.theta1', True, 'plant.theta1', 'is not a number'),
    ('plant.theta1', [0.4], 'plant.theta1', 'is not a number'),
    ('plant.substeps', 1.5, 'plant.substeps', 'is not a whole number'),
    ('plant.noise_model', 3, 'plant.noise_model', 'is not a string'),
]

# The same refusals through the command line (--param values are parsed as YAML).
BAD_CLI = [
    (['--param', 'ii_observer.k1=-1'], 'ii_observer.k1', 'must be a finite number > 0'),
    (['--param', 'plant.theta1=nan'], 'plant.theta1', 'must be a finite number'),
    (['--param', 'sm_observer.c1=0'], 'sm_observer.c1', 'must be a finite number > 0'),
    (['--param', 'sim_clock.dt=0'], 'sim_clock.dt', 'must be a finite number > 0'),
    (['--param', 'sim_clock.dt=-0.001'], 'sim_clock.dt', 'must be a finite number > 0'),
    (['--duration', '0'], 'sim_clock.duration', 'must be a finite number > 0'),
    (['--duration', '-1'], 'sim_clock.duration', 'must be a finite number > 0'),
    (['--param', 'plant.substeps=0'], 'plant.substeps', 'must be an integer >= 1'),
    (['--param', 'controller.active_observer=kalman_observer'], 'controller.active_observer',
     'must be one of'),
    (['--param', 'plant.bogus=1'], 'plant.bogus', 'unknown parameter'),
    (['--param', 'plant.theta1=abc'], 'plant.theta1', 'is not a number'),
    (['--param', 'plant.theta1'], 'plant.theta1', 'NODE.NAME=VALUE'),
    (['--noise', '-1'], 'plant.noise', 'must be a finite number >= 0'),
    (['--observer', 'kalman_observer'], '--observer kalman_observer', 'unknown observer'),
]


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text, encoding='utf-8')
    return str(path)


# The bad config files, built in tmp_path: (name, text or None for a missing file, param, rule)
BAD_FILES = [
    ('malformed.yaml', 'plant:\n  ros__parameters:\n    theta1: [0.4, 1.0\n', 'malformed.yaml',
     'malformed YAML'),
    ('tabs.yaml', 'plant:\n\tros__parameters: {theta1: 1}\n', 'tabs.yaml', 'malformed YAML'),
    ('missing.yaml', None, 'missing.yaml', 'no such file'),
    ('unknown_param.yaml', 'plant:\n  ros__parameters:\n    thetta1: 0.4\n', 'plant.thetta1',
     'unknown parameter'),
    ('unknown_shared.yaml', '/**:\n  ros__parameters:\n    dtt: 0.001\n', '/**.dtt',
     'unknown parameter'),
    ('unknown_node.yaml', 'plants:\n  ros__parameters:\n    theta1: 0.4\n', "'plants'",
     'unknown node'),
    ('wrong_type.yaml', 'plant:\n  ros__parameters:\n    theta1: [0.4, 1.0]\n', 'plant.theta1',
     'is not a number'),
    ('bad_value.yaml', 'ii_observer:\n  ros__parameters:\n    k1: -1.0\n', 'ii_observer.k1',
     'must be a finite number > 0'),
    ('nan_value.yaml', 'plant:\n  ros__parameters:\n    theta1: .nan\n', 'plant.theta1',
     'must be a finite number'),
    ('bad_dt.yaml', '/**:\n  ros__parameters:\n    dt: 0.0\n', '.dt',
     'must be a finite number > 0'),
    ('list.yaml', '- plant\n- theta1\n', 'list.yaml', 'expected a ROS 2 parameters file'),
    ('one_node_dt.yaml', 'plant:\n  ros__parameters:\n    dt: 0.002\n', 'dt',
     'must be one value for the whole graph'),
    ('no_ros_parameters.yaml', 'plant:\n  theta1: 0.4\n', 'plant', 'ros__parameters'),
]


@pytest.mark.timeout(10)
@pytest.mark.parametrize('key,value,name,rule', BAD_VALUES,
                         ids=['%s=%r' % (k, v) for k, v, _, _ in BAD_VALUES])
def test_bad_value_refused_by_name(key, value, name, rule):
    """
    load() refuses the value with a ConfigError naming the parameter and the rule.
    """
    with pytest.raises(ConfigError) as info:
        config.load(overrides=[(key, value)])
    msg = str(info.value)
    assert name in msg and rule in msg, msg


@pytest.mark.timeout(10)
def test_unknown_parameter_of_a_known_node_lists_its_parameters(tmp_path):
    """
    A misspelt parameter of a real node names the node and lists what it has.

    An unknown node gets a different text: the list of nodes.
    """
    with pytest.raises(ConfigError) as info:
        config.load(overrides=[('ii_observer.nosuch', 1)])
    msg = str(info.value)
    assert "ii_observer has no 'nosuch'" in msg, msg
    for name in config.SCHEMA['ii_observer']:
        assert name in msg.split('its parameters:')[1], msg
    with pytest.raises(ConfigError) as node_info:
        config.load(overrides=[('nosuch_node.k1', 1)])
    assert "no node 'nosuch_node'" in str(node_info.value)
    assert str(node_info.value) != msg
    path = _write(tmp_path, 'typo.yaml', 'ii_observer:\n  ros__parameters:\n    kk1: 2.0\n')
    with pytest.raises(ConfigError) as file_info:
        config.load(path)
    assert 'ii_observer.kk1' in str(file_info.value)
    assert 'k1' in str(file_info.value).split('ii_observer has:')[1]


@pytest.mark.timeout(10)
@pytest.mark.parametrize('name,text,what,rule', BAD_FILES, ids=[f[0] for f in BAD_FILES])
def test_bad_file_refused(tmp_path, name, text, what, rule):
    """
    A missing, malformed or wrong parameters file is refused naming the file or parameter.
    """
    path = str(tmp_path / name) if text is None else _write(tmp_path, name, text)
    with pytest.raises(ConfigError) as info:
        config.load(path)
    msg = str(info.value)
    assert what in msg and rule in msg, msg


@pytest.mark.timeout(10)
def test_cross_parameter_rules():
    """
    The active observer and scheduled swaps must be among the running observers.
    """
    with pytest.raises(ConfigError, match='not among controller.observers'):
        config.load(overrides=[('controller.observers', ['ii_observer']),
                               ('controller.active_observer', 'sm_observer')])
    with pytest.raises(ConfigError, match='swap_schedule'):
        config.load(overrides=[('controller.observers', ['ii_observer']),
                               ('controller.swap_schedule', '1.0:sm_observer')])
    with pytest.raises(ConfigError, match='must not repeat'):
        config.load(overrides=[('controller.observers', ['ii_observer', 'ii_observer'])])
    with pytest.raises(ConfigError, match='sines_amplitudes/sines_frequencies'):
        config.load(overrides=[('controller.reference', 'sines'),
                               ('controller.sines_amplitudes', [0.5])])
    cfg = config.load(overrides=[('controller.reference', 'sines')])
    assert cfg['controller']['sines_amplitudes'] == [0.5, 0.3]


def _approx_equal(a, b):
    return a == b or (isinstance(a, float) and math.isclose(a, b, rel_tol=0, abs_tol=1e-15))


@pytest.mark.timeout(10)
def test_paper_config_matches_spec():
    """
    The packaged config/paper.yaml holds the values of SPEC section 2.
    """
    cfg = config.load()
    want = {
        'plant': dict(theta1=0.4, theta2=1.0, vartheta=100.0, x1_0=0.1, x2_0=0.5,
                      noise_model='paper', noise=0.0, seed=0, dt=1e-3, substeps=10),
        'controller': dict(alpha1=0.49, alpha2=1.4, vartheta=100.0, reference='paper',
                           active_observer='ii_observer', dt=1e-3,
                           observers=['ii_observer', 'sm_observer'], swap_schedule=''),
        'ii_observer': dict(k1=1.0, x2I_0=0.0, theta1I_0=0.0, theta2I_0=0.0, vartheta=100.0,
                            dt=1e-3, substeps=10),
        'sm_observer': dict(c1=0.5, c2=25.0, theta_bar=[0.2, 0.5], xh1_0=0.0, xh2_0=0.1,
                            theta_hat_0=[-0.5, -9.306852821501208], gamma_0=[500.0, 500.0],
                            velocity_sign_source='true_state', vartheta=100.0, dt=1e-3,
                            substeps=10),
        'sim_clock': dict(dt=1e-3, duration=150.0),
        'recorder': dict(dt=1e-3, duration=150.0),
    }
    for node, values in want.items():
        for name, value in values.items():
            assert cfg[node][name] == value, (node, name, cfg[node][name], value)
    assert config.ticks(cfg) == 150000
    # the SM's initial estimates are the I&I output map at x1(0), x2I(0), theta_I(0)
    ii, sm, p = cfg['ii_observer'], cfg['sm_observer'], cfg['plant']
    xh2 = ii['x2I_0'] + ii['k1'] * p['x1_0']
    assert sm['xh2_0'] == pytest.approx(xh2, abs=1e-15)
    assert sm['theta_hat_0'][0] == pytest.approx(
        ii['theta1I_0'] - p['vartheta'] / (2 * ii['k1']) * xh2 ** 2, abs=1e-12)
    assert sm['theta_hat_0'][1] == pytest.approx(
        ii['theta2I_0'] - math.log(math.cosh(p['vartheta'] * xh2)) / ii['k1'], abs=1e-12)
    # the controller's poles are both at -0.7
    assert cfg['controller']['alpha1'] == pytest.approx(0.7 ** 2)
    assert cfg['controller']['alpha2'] == pytest.approx(2 * 0.7)


@pytest.mark.timeout(10)
def test_file_and_overrides_merge_over_the_paper(tmp_path):
    """
    A partial file keeps the paper's other values; a shared override reaches every node.
    """
    path = _write(tmp_path, 'k1.yaml', 'ii_observer:\n  ros__parameters:\n    k1: 3.0\n'
                  '/**:\n  ros__parameters:\n    substeps: 4\n')
    cfg = config.load(path, overrides=[('sim_clock.dt', 5e-4), ('plant.noise', '3e-4')])
    assert cfg['ii_observer']['k1'] == 3.0
    assert cfg['plant']['theta1'] == 0.4
    assert cfg['plant']['noise'] == 3e-4
    for node in config.NODES:
        if 'dt' in cfg[node]:
            assert cfg[node]['dt'] == 5e-4, node
        if 'substeps' in cfg[node]:
            assert cfg[node]['substeps'] == 4, node
    assert config.ticks(cfg) == 300000


@pytest.mark.timeout(10)
def test_params_yaml_round_trip(tmp_path):
    """
    The parameters file rendered for the nodes loads back to the same configuration.
    """
    cfg = config.load(overrides=[('ii_observer.k1', 2.5), ('plant.noise', 3e-4),
                                 ('controller.swap_schedule', '0.5:sm_observer')])
    path = _write(tmp_path, 'params.yaml', config.to_params_yaml(cfg))
    back = config.load(path)
    assert back == cfg


@pytest.mark.timeout(10)
def test_parse_override():
    """
    NODE.NAME=VALUE parses its value as YAML; anything else is refused.
    """
    assert config.parse_override('ii_observer.k1=3') == ('ii_observer.k1', 3)
    assert config.parse_override('controller.observers=[ii_observer]') == (
        'controller.observers', ['ii_observer'])
    assert config.parse_override('controller.swap_schedule=0.5:sm_observer') == (
        'controller.swap_schedule', '0.5:sm_observer')
    for bad in ('k1=3', 'ii_observer.k1'):
        with pytest.raises(ConfigError, match='NODE.NAME=VALUE'):
            config.parse_override(bad)


def _run_reference(rosmotor_bin, tmp_path, args):
    bag = str(tmp_path / 'bag')
    proc = subprocess.run([rosmotor_bin, 'reference', '--quiet', '--duration', '0.01',
                           '--bag', bag] + args, capture_output=True, text=True,
                          timeout=60, cwd=str(tmp_path))
    return proc, bag


@pytest.mark.timeout(90)
@pytest.mark.parametrize('args,name,rule', BAD_CLI, ids=[' '.join(a) for a, _, _ in BAD_CLI])
def test_cli_refuses_bad_value(rosmotor_bin, tmp_path, args, name, rule):
    """
    ``rosmotor reference`` exits non-zero naming the parameter, without a traceback or a bag.
    """
    proc, bag = _run_reference(rosmotor_bin, tmp_path, args)
    assert proc.returncode != 0
    assert name in proc.stderr and rule in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr
    assert not os.path.exists(bag)


@pytest.mark.timeout(90)
@pytest.mark.parametrize('name,text,what,rule', BAD_FILES[:4], ids=[f[0] for f in BAD_FILES[:4]])
def test_cli_refuses_bad_file(rosmotor_bin, tmp_path, name, text, what, rule):
    """
    ``rosmotor reference --config`` with a bad file exits non-zero naming it.
    """
    path = str(tmp_path / name) if text is None else _write(tmp_path, name, text)
    proc, bag = _run_reference(rosmotor_bin, tmp_path, ['--config', path])
    assert proc.returncode != 0
    assert what in proc.stderr and rule in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr
    assert not os.path.exists(bag)


@pytest.mark.timeout(90)
def test_cli_accepts_good_values(rosmotor_bin, tmp_path):
    """
    The same command with valid values runs and writes its bag (the refusals are specific).
    """
    proc, bag = _run_reference(rosmotor_bin, tmp_path, [
        '--param', 'ii_observer.k1=2', '--param', 'sim_clock.dt=0.002', '--noise', '3e-4'])
    assert proc.returncode == 0, proc.stderr
    assert os.path.isfile(os.path.join(bag, 'metadata.yaml'))


@pytest.mark.timeout(60)
def test_importing_the_bag_writer_or_the_configuration_loads_no_plugin():
    """Plugins are discovered when a command first reads the observers, never at import."""
    code = ('import sys\n'
            'import rosmotor.wire.bag, rosmotor.config, rosmotor.wire.baginfo\n'
            'print(sorted(m for m in sys.modules if m.startswith("rosmotor.observers")))\n'
            'from rosmotor import config\n'
            'print(config.OBSERVERS[:2], "ii_observer" in config.SCHEMA)\n')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       timeout=50)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ['[]', "('ii_observer', 'sm_observer') True"]


@pytest.mark.parametrize('text, hosts', [
    ('10.0.0.2', ['10.0.0.2']), ('::1', ['::1']), ('desk', ['desk']),
    ('fe80::2,robot.local', ['fe80::2', 'robot.local']),
])
def test_peers_are_ip_addresses_of_either_family_or_host_names(text, hosts):
    from rosmotor.graph.domains import parse_peers
    assert parse_peers(text) == hosts


@pytest.mark.parametrize('text, bad', [('a b', "'a b'"), ('-x', "'-x'"), ('a..b', "'a..b'"),
                                       ('desk,', 'an empty entry'), (':::', "':::'")])
def test_a_peer_that_is_no_host_is_named(text, bad):
    from rosmotor.graph.domains import parse_peers, PeerError
    with pytest.raises(PeerError) as e:
        parse_peers(text)
    assert str(e.value).startswith('--peers %s: %s is not a host name or address' % (text, bad))
