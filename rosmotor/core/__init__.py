"""
The paper's mathematics, free of ROS.

Models are plain functions ``f(t, x, u, params)`` over floats (``math``); RK4 is
kept apart from them (:mod:`.integrate`); :mod:`.loop` holds each component's
step and the tick of SPEC section 3. numba compiles them as they are written
(:mod:`.jit`); Python runs the same functions with the same floats.
"""
