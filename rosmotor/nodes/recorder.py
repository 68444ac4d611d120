"""
recorder: writes every topic of the run to a rosbag2/MCAP bag.

Subscribes to the SPEC topics as raw CDR (no re-serialisation) and writes each
tick, complete, in canonical topic order with log time = header stamp. It
reports its progress on /recorder/progress (the clock lets it lag a bounded
number of ticks) and ends when it holds every message of the last tick. On
Ctrl-C or SIGTERM it closes the bag with every complete tick; marked failed when a
node of the run diverged (in its process, or as the launcher wrote beside the run
description: :func:`rosmotor.wire.bag.mark_run_failed`).

If the bag cannot be written (a full disk), it prints one line naming the bag
and the cause, leaves the bag unclosed with what reached the disk (readable
with ``rosmotor bag info``, which reports the write error) and exits with
:data:`EXIT_DISK` (other write errors: 2).
"""
from collections import deque
from contextlib import suppress
import os
import sys

import yaml

from rosmotor.nodes.base import LATCHED_QOS, LAUNCH_QOS, LAUNCH_TOPIC, PROGRESS_TOPIC, \
    RosmotorNode, run_node
from rosmotor.wire import bag as bag_mod
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagError, BagWriteError, BagWriter
from rosmotor.wire.beats import merge_hosts, read_beat

#: Exit code of a recorder stopped because the disk of its bag is full (ENOSPC,
#: EDQUOT), so that the launcher can say so; any other write error exits 2.
EXIT_DISK = bag_mod.EXIT_DISK
#: Exit code of a recorder stopped by any other write error.
EXIT_WRITE = 2

# The exit code of a write error met while opening or closing the bag, where
# run_node does not take it from the node; main() returns it.
_write_failure = [0]


class RecorderNode(RosmotorNode):
    """
    Streams the run to a bag, tick by tick.
    """

    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        cfg = self.cfg
        if not cfg['bag']:
            raise BagError('recorder: parameter bag (the output directory) is not set')
        if cfg['run_file']:
            with open(cfg['run_file'], encoding='utf-8') as f:
                run = yaml.safe_load(f)
        else:
            run = {'source': 'graph', 'config': {'recorder': dict(cfg)}}
        self.n = self.clock_ticks.n
        self.topics = msgs.topics(cfg['observers'])
        self.lockstep = [t.name for t in self.topics if t.lockstep]
        self.i_torque = self.lockstep.index('/controller/torque')
        try:
            self.writer = BagWriter(cfg['bag'], cfg['observers'], run)
        except BagWriteError as e:
            _write_failure[0] = EXIT_DISK if e.disk_full else EXIT_WRITE
            raise
        self.write_failed = None
        # {tick: [row of messages by lockstep topic, expected messages still missing]}
        self.buf = {}
        self.strings = deque()
        self.next = 0
        self.active = None
        self.progress_file = cfg['progress_file']
        self.pub = self.raw_pub(PROGRESS_TOPIC, msgs.CLOCK)
        sinks = RosmotorNode.local_sinks
        if sinks is not None:
            # Composed: the nodes built after us hand us what they publish.
            for i, name in enumerate(self.lockstep):
                sinks[name] = self._storer(i)
            sinks['/controller/active_observer'] = self._on_string
        else:
            for i, name in enumerate(self.lockstep):
                self.raw_sub(name, self.topics[i].msgtype, self._storer(i))
            self.raw_sub('/controller/active_observer', msgs.STRING, self._on_string,
                         LATCHED_QOS)
        self.expected = [True] * len(self.lockstep)
        self.n_expected = len(self.lockstep)
        self.on_node_exit(self._on_node_exit)
        # Who ran what: each launcher of the run says so (the hosts of a split graph).
        self.order = ['sim_clock', 'plant'] + list(cfg['observers']) + ['controller', 'recorder']
        self.raw_sub(LAUNCH_TOPIC, msgs.STRING, self._on_launcher, LAUNCH_QOS)

    def _on_node_exit(self, name):
        if name not in self.cfg['observers']:
            return
        gone = msgs.observer_topics(name)
        self.expected = [e and t not in gone for e, t in zip(self.expected, self.lockstep)]
        self.n_expected = sum(self.expected)
        for entry in self.buf.values():
            entry[1] = sum(1 for d, e in zip(entry[0], self.expected) if d is None and e)
        self.get_logger().warning('%s ended: recording the other topics from tick %d on'
                                  % (name, self.next))
        self._flush()

    def _storer(self, i):
        tick, width = self.clock_ticks.tick, len(self.lockstep)

        def callback(data):
            k = tick(msgs.stamp_of(data))
            if k < self.next:
                return  # a transient-local repeat of a tick already written
            entry = self.buf.get(k)
            if entry is None:
                entry = self.buf[k] = [[None] * width, self.n_expected]
            row = entry[0]
            if row[i] is None and self.expected[i]:
                entry[1] -= 1
            row[i] = data
            if k == self.next:
                self._flush()
        return callback

    def _on_launcher(self, data):
        said = read_beat(msgs.decode_string(data))
        if said is None or self.write_failed is not None or self.writer.closed:
            return
        hosts = {h: list(n) for h, n in (self.writer.run.get('hosts') or {}).items()}
        if merge_hosts(hosts, said['host'], said['nodes'], self.order):
            with suppress(OSError):
                self.writer.set_run('hosts', hosts)

    def _on_string(self, data):
        self.strings.append(msgs.unpadded_string(data))
        self._flush()

    def _flush(self):
        try:
            self._write_ready()
        except BagWriteError as e:
            self._write_failed(e)

    def _write_failed(self, err):
        # One line, no traceback: the bag and the cause; what was written stays readable.
        self.write_failed = err
        print('recorder: %s' % err, file=sys.stderr, flush=True)
        code = EXIT_DISK if err.disk_full else EXIT_WRITE
        self.exit_code = code
        self.done = True
        RosmotorNode.failed = True
        # What the bag really holds, not the ticks handed to the writer.
        self.next = err.readable
        with suppress(OSError):
            self._report()
        return code

    def _write_ready(self):
        write, names = self.writer.write, self.lockstep
        while not self.done:
            entry = self.buf.get(self.next)
            if entry is None or entry[1] > 0:
                return   # messages of this tick still missing
            row = entry[0]
            active = msgs.frame_id_of(row[self.i_torque])
            latched = None
            if active != self.active:
                if not self.strings:
                    return
                latched = self.strings.popleft()
            del self.buf[self.next]
            stamp = self.clock_ticks.stamp(self.next)
            for name, data in zip(names, row):
                if data is not None:
                    write(name, stamp, data)
            if latched is not None:
                write('/controller/active_observer', stamp, latched)
                self.active = active
            self.pub.publish(msgs.encode_clock(stamp))
            self.next += 1
            if self.next % 100 == 0 or self.next == self.n:
                self._report()
            if self.next == self.n:
                self.writer.close()
                self.done = True

    def _report(self):
        if self.progress_file:
            tmp = self.progress_file + '.tmp'
            with open(tmp, 'w') as f:
                f.write('%d %d\n' % (self.next, self.n))
            os.replace(tmp, self.progress_file)

    def close(self):
        if self.write_failed is not None:
            return
        # A node diverged: in this process (composed), or as the launcher says (its marker).
        failed = RosmotorNode.failure or bag_mod.run_failure(self.cfg['run_file'])
        try:
            self.writer.close(failed=failed)
        except BagWriteError as e:
            _write_failure[0] = self._write_failed(e)
            return
        self._report()


def main(args=None):
    """
    Run the recorder node.
    """
    code = run_node(RecorderNode, 'recorder', __doc__, args)
    return _write_failure[0] or code


if __name__ == '__main__':
    sys.exit(main())
