"""
Bags and the wire format: CDR messages (:mod:`~rosmotor.wire.msgs`), rosbag2/MCAP
bags (:mod:`~rosmotor.wire.bag`) and what a bag holds (:mod:`~rosmotor.wire.baginfo`).
"""
