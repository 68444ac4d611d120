"""
rosmotor bags: rosbag2 directories with MCAP storage.

rosmotor writes them itself (:class:`BagWriter`, on the MCAP writer of
:mod:`rosmotor.wire.mcapfile`) and reads them with numpy through the MCAP
summary, or with rosbags' reader where a bag is not one rosmotor writes.
Every bag holds the run's full configuration twice: in metadata.yaml's
``custom_data`` (written on close) and in ``rosmotor_run.yaml`` beside the
MCAP file (written on open, so it survives a killed recorder). A bag whose
run failed is closed with ``failed`` in both.

One module a concern, their public names gathered here:

- :mod:`~rosmotor.wire.bag.base`: the names of a bag's parts and the errors;
- :mod:`~rosmotor.wire.bag.lock`: the reservation of an output bag;
- :mod:`~rosmotor.wire.bag.writer`: :class:`BagWriter`;
- :mod:`~rosmotor.wire.bag.reader`: the run description, the messages, what
  an unclosed bag holds;
- :mod:`~rosmotor.wire.bag.packed`: the packed reading of a chunked MCAP file.
"""
from rosmotor.wire.bag.base import (
    BagError, BagWriteError, describe_failure, describe_os_error, DISK_FULL, EXIT_DISK, FAILED,
    FAILED_MARKER, FORMAT, Layout, mark_run_failed, run_failure, RUN_FILE, write_error,
    WRITE_ERROR_MARKER)
from rosmotor.wire.bag.lock import (
    BagInUse, BagReservation, check_bag_path, HOLDER_ENV, reserve_bag)
from rosmotor.wire.bag.packed import Messages
from rosmotor.wire.bag.reader import (
    bag_holds, failed_bag, read_messages, read_raw, Run, run_info, scan_stream)
from rosmotor.wire.bag.writer import BagWriter, LIBRARY

__all__ = [
    'BagError', 'BagInUse', 'BagReservation', 'BagWriteError', 'BagWriter', 'bag_holds',
    'check_bag_path', 'describe_failure', 'describe_os_error', 'DISK_FULL', 'EXIT_DISK', 'FAILED',
    'failed_bag', 'FAILED_MARKER', 'FORMAT', 'HOLDER_ENV', 'Layout', 'LIBRARY', 'mark_run_failed',
    'Messages', 'read_messages', 'read_raw', 'reserve_bag', 'Run', 'run_failure', 'run_info',
    'RUN_FILE', 'scan_stream', 'WRITE_ERROR_MARKER', 'write_error']
