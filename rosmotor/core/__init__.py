"""
The paper's mathematics, free of ROS.

Models are functions ``f(t, x, u, params)`` of a state tuple ``x`` and a held
input tuple ``u``; integrators are kept apart from them (:mod:`.integrate`).
Every function works on Python floats (single runs, nodes, the reference loop)
and on numpy arrays of one shape (batch sweeps), through the ``ops`` argument.
"""
