"""
Running graphs: node processes (:mod:`~rosmotor.graph.processes`), ROS domains
(:mod:`~rosmotor.graph.domains`), the launcher (:mod:`~rosmotor.graph.launch`),
parameters of running nodes and replay over DDS.
"""
