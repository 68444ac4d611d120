"""
Offline analysis: comparison of recorded runs, the paper's figures, k1 sweeps.

Nothing here imports ROS; matplotlib is imported only where figures are drawn.
"""
