"""
The closed loop of SPEC section 3 in one process, without ROS.

:mod:`~rosmotor.sim.reference` runs one configuration tick by tick (``rosmotor
reference``, and the oracle of every graph test); :mod:`~rosmotor.sim.batch`
runs many at once over numpy arrays (the sweeps and the report's batch runs).
Both drive the components of :mod:`rosmotor.core.loop` and the observer plugins.
"""
