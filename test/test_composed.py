"""Composed mode: all nodes in one process share one /clock subscription."""
import os

import pytest


@pytest.mark.graph
@pytest.mark.timeout(120)
def test_shared_time_source_drives_every_node_clock(tmp_path, domain, monkeypatch):
    import rclpy
    from rosmotor import config
    from rosmotor.nodes.base import spin
    from rosmotor.nodes.composed import build, share_time_source
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    cfg = config.load(overrides=[('sim_clock.duration', 0.3)])
    cfg['recorder']['bag'] = str(tmp_path / 'bag')
    params = tmp_path / 'params.yaml'
    params.write_text(config.to_params_yaml(cfg))
    rclpy.init()
    nodes = []
    try:
        nodes = build(cfg['controller']['observers'],
                      ['--ros-args', '--params-file', str(params)])
        share_time_source(nodes)
        subs = sum(1 for n in nodes for s in n.subscriptions if s.topic_name == '/clock')
        # One /clock subscription for the clocks (the recorder's time source),
        # plus the plant's; the recorder is fed by the publishers directly and
        # subscribes to no lockstep topic.
        assert subs == 2
        rec_subs = {s.topic_name for s in nodes[0].subscriptions}
        assert not rec_subs & {'/controller/torque', '/plant/measurement',
                               '/controller/active_observer'}
        spin(nodes, until=lambda: nodes[0].done)
        for n in nodes:
            assert n.get_parameter('use_sim_time').value is True
        ends = {n.get_clock().now().nanoseconds for n in nodes}
        # Every node's clock follows /clock (the last tick or one just before it).
        assert ends and min(ends) >= 200000000, ends
        assert max(ends) <= 299000000
    finally:
        for n in nodes:
            n.close()
            n.destroy_node()
        rclpy.try_shutdown()
    assert os.path.isfile(os.path.join(str(tmp_path / 'bag'), 'metadata.yaml'))
