"""
The closed loop of SPEC section 3 in one process, without ROS.

:mod:`~rosmotor.sim.reference` runs one configuration tick by tick (``rosmotor
reference``, and the oracle of every graph test); :mod:`~rosmotor.sim.batch`
runs many of them, one compiled trace each, over this machine's cores (the
sweeps and the report's batch runs).
"""
