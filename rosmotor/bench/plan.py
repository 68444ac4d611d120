"""
What ``rosmotor bench`` measures, and how long: the full plan and ``--quick``.
"""
from typing import NamedTuple, Tuple


class Plan(NamedTuple):
    """
    Sizes of every measurement (ticks, simulated seconds, runs).
    """

    name: str
    repeat: int                  # ROS measurements: best of this many
    pingpong_rounds: int
    pingpong_warmup: int
    skeleton_multi_ticks: int
    skeleton_composed_ticks: int
    whatif_ticks: int
    product_multi_s: float
    product_composed_s: float
    linear_long_s: float
    core_ticks: int
    reference_s: float
    peer_s: float                # python-control against rosmotor reference
    scalar_s: float
    batch_runs: Tuple[int, ...]
    batch_s: float
    report_s: Tuple[float, float]
    extras_s: float
    linear_repeat: int
    profile_graph_s: float
    profile_core_ticks: int
    live_s: float = 20.0         # the composed graph with and without the view (0: not run)
    live_ticks: int = 20000      # the view alone, in process
    hosts_s: float = 15.0        # the graph split across two hosts, and on one


FULL = Plan('full', repeat=2, pingpong_rounds=5000, pingpong_warmup=500,
            skeleton_multi_ticks=10000, skeleton_composed_ticks=30000, whatif_ticks=20000,
            product_multi_s=15.0, product_composed_s=20.0, linear_long_s=60.0,
            core_ticks=10000, reference_s=20.0, peer_s=150.0, scalar_s=10.0,
            batch_runs=(20, 36, 256, 1024, 4096), batch_s=1.0, report_s=(15.0, 150.0),
            extras_s=3.0,
            linear_repeat=2,
            profile_graph_s=5.0, profile_core_ticks=3000)

QUICK = Plan('quick', repeat=1, pingpong_rounds=1000, pingpong_warmup=200,
             skeleton_multi_ticks=2000, skeleton_composed_ticks=3000, whatif_ticks=2000,
             product_multi_s=2.0, product_composed_s=3.0, linear_long_s=6.0,
             core_ticks=2000, reference_s=2.0, peer_s=2.0, scalar_s=1.0,
             batch_runs=(20, 256), batch_s=0.5, report_s=(0.2, 0.5), extras_s=0.2,
             linear_repeat=1,
             profile_graph_s=1.0, profile_core_ticks=500, live_s=0.0, live_ticks=2000,
             hosts_s=0.5)
