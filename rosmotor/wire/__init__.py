"""
Bags and the wire format: CDR messages (:mod:`~rosmotor.wire.msgs`), rosbag2/MCAP
bags (:mod:`~rosmotor.wire.bag`, one module a concern: writer, reader, packed
reading, reservation), written by the MCAP writer of
:mod:`~rosmotor.wire.mcapfile`, and what a bag holds (:mod:`~rosmotor.wire.baginfo`).
"""
