"""
``rosmotor bag info`` and ``rosmotor replay``.

``bag info`` describes any rosmotor bag, including one that was not closed
(recorder killed or stopped by a write error: no metadata.yaml, no MCAP
summary) or whose MCAP file is truncated: it then scans the MCAP stream and
reports what is readable. ``replay`` publishes a bag's topics on the sim
clock; with ``--observer`` it drives a fresh observer node in lockstep with
the recorded measurement and torque and records what it estimates.
"""
import glob
import os
import sys
from typing import List, Tuple


from rosmotor.config import dump_yaml
from rosmotor.wire import mcapfile, msgs
from rosmotor.wire.bag import (
    BagError, FAILED, failed_bag, read_raw, run_info, scan_stream, write_error)
from rosmotor.wire.bag.packed import decompressors


def _mcap_file(path):
    files = sorted(glob.glob(os.path.join(path, '*.mcap')))
    if not files:
        raise BagError('bag %s: no .mcap file (not a rosbag2/MCAP bag)' % path)
    return files[0]


def integrity(raw, dt_ns, lockstep):
    """
    Check lockstep topics: stamps = log times = k*dt for k < N, no gaps.

    N is the number of /clock ticks. An observer's topics may stop early (the
    node ended and the run went on without it): they must then hold a gapless
    prefix of the ticks. Returns ``(n_ticks, [problems], {observer: ticks})``.
    """
    problems = []
    counts = {t: len(raw.get(t, [])) for t in lockstep}
    n = min(counts.values()) if counts else 0
    ended = {}
    if '/clock' in counts:
        n = min(c for t, c in counts.items() if not t.endswith(('/estimate', '/parameters')))
    for t in lockstep:
        if counts[t] != n:
            observer = t.split('/')[1]
            if counts[t] < n and t.endswith(('/estimate', '/parameters')):
                ended[observer] = min(ended.get(observer, n), counts[t])
            else:
                problems.append('%s holds %d messages, other topics %d' % (t, counts[t], n))
        for k, (log_time, data) in enumerate(raw.get(t, [])):
            if log_time != k * dt_ns or msgs.stamp_of(data) != log_time:
                problems.append('%s: message %d is stamped %d ns, expected %d ns'
                                % (t, k, msgs.stamp_of(data), k * dt_ns))
                break
    return n, problems, ended


def crc_check(path: str, dt_ns: int) -> Tuple[List[str], str]:
    """
    Check every CRC of a bag's MCAP file (:func:`rosmotor.wire.mcapfile.check_crcs`).

    Returns
    -------
    tuple
        ``(damage, summary)``: one phrase per damaged part, naming a damaged
        chunk and the ticks it holds (none for a sound file), and one phrase
        saying what was checked. A file cut short or otherwise malformed is
        left to the reading of the bag, whose reason names it.
    """
    try:
        with open(_mcap_file(path), 'rb') as f:
            found = mcapfile.check_crcs(f, decompressors())
    except (OSError, mcapfile.McapError) as e:
        return ['the MCAP file cannot be read (%s)' % e], 'not checked'
    damage = []
    for d in found.damage:
        if d.part == 'chunk':
            where = 'chunk %d of %d (offset %d' % (d.chunk, found.chunks, d.offset)
            if d.end_time:
                where += ', ticks %d .. %d' % (d.start_time // dt_ns, d.end_time // dt_ns)
            damage.append(where + ') ' + d.detail)
        elif d.part == 'record':
            # A file cut short or malformed: what its reading reports (and scans) says more.
            continue
        else:
            damage.append('the %s %s' % (d.part, d.detail))
    checked, absent = _parts(found.checked), _parts(found.absent)
    summary = 'the CRCs of %s check out' % checked if checked else 'no CRC checked'
    if absent:
        summary += '; none written (0, not computed) for %s' % absent
    return damage, summary


def _parts(names: List[str]) -> str:
    # 'chunk 1', 'chunk 2', 'summary' -> '2 chunk(s) and the summary'
    n = sum(1 for p in names if p.startswith('chunk '))
    parts = (['%d chunk(s)' % n] if n else []) + ['the ' + p for p in names
                                                  if not p.startswith('chunk ')]
    return ', '.join(parts[:-1]) + ' and ' + parts[-1] if len(parts) > 1 else ''.join(parts)


def failure_note(path):
    """
    One line saying that bag ``path`` is from a failed run, or None (any other bag).
    """
    try:
        run = run_info(path)
        observers = run['config']['controller']['observers']
    except (BagError, KeyError, TypeError):
        return None
    n = failed_bag(path, [run['observer']] if 'replay_of' in run else observers)
    if n is None:
        return None
    return ('bag %s is from a failed run (%s): it holds %d of %s planned ticks'
            % (path, run[FAILED], n, run.get('ticks', '?')))


def bag_info(path, stream=sys.stdout, err=None):
    """
    Print what a bag holds; returns the exit code (0 complete, 1 damaged).

    A bag that is not closed or whose MCAP file cannot be read through its
    index also gets one line on ``err`` (default: stderr) naming it, for scripts
    that read only the exit code and stderr.
    """
    if not os.path.exists(path):
        raise BagError('bag %s: no such file or directory' % path)
    if not os.path.isdir(path):
        raise BagError('bag %s: not a rosbag2 directory' % path)
    run = run_info(path)
    cfg = run['config']
    dt = cfg['sim_clock']['dt']
    dt_ns = int(round(dt * 1e9))
    observers = cfg['controller']['observers']
    if 'replay_of' in run:
        observers = [run['observer']]
    topics = msgs.topics(observers)
    lockstep = [t.name for t in topics if t.lockstep]
    w = stream.write
    w('bag:      %s\n' % path)
    w('source:   %s' % run.get('source', '?'))
    for key in ('observer', 'composed', 'replay_of'):
        if key in run:
            w('   %s: %s' % (key, run[key]))
    w('\n')
    hosts = run.get('hosts')
    if isinstance(hosts, dict) and hosts:
        said = ['%s (%s)' % (h, ', '.join(map(str, n))) for h, n in sorted(hosts.items())]
        w('hosts:    %s\n' % '; '.join(said))
    code = 0
    raw = damage = crc = None
    crc_damage: List[str] = []
    if os.path.isfile(os.path.join(path, 'metadata.yaml')):
        # Bytes that are not what was written are never read as data.
        crc_damage, crc = crc_check(path, dt_ns)
        try:
            raw = None if crc_damage else read_raw(path)
        except BagError as e:
            # The index or summary is broken (e.g. a truncated file): the stream may still
            # hold complete ticks, so scan it as for a bag that was not closed.
            damage = getattr(e, 'reason', str(e))
    if raw is not None:
        n, problems, ended = integrity(raw, dt_ns, lockstep)
        if run.get(FAILED):
            code = 1
            why = 'FAILED (the run stopped: %s)' % run[FAILED]
            w('state:    %s; closed with the %d tick(s) computed before (metadata.yaml and '
              'indexed MCAP)\n' % (why, n))
            (err or sys.stderr).write('rosmotor: bag %s: %s; %d complete ticks readable\n'
                                      % (path, why, n))
        else:
            w('state:    complete (metadata.yaml and indexed MCAP)\n')
        w('sim time: %.6g .. %.6g s, %d ticks of dt = %g s (%d planned)\n'
          % (0.0, (n - 1) * dt if n else 0.0, n, dt, run.get('ticks', -1)))
        w('topics:\n')
        for t in topics:
            w('  %-30s %-28s %8d\n' % (t.name, t.msgtype, len(raw.get(t.name, []))))
        for extra in sorted(set(raw) - {t.name for t in topics}):
            w('  %-30s %-28s %8d\n' % (extra, '?', len(raw[extra])))
        for observer, m in sorted(ended.items()):
            w('note:     %s stops at tick %d (the node ended; the run went on without it)\n'
              % (observer, m))
        if problems:
            code = 1
            w('integrity: DAMAGED\n' + ''.join('  - %s\n' % p for p in problems))
        else:
            w('integrity: every lockstep topic holds ticks 0..%d, no gaps\n' % (n - 1))
        w('crc:      %s\n' % crc)
    else:
        code = 1
        counts, last, problem = scan_stream(_mcap_file(path))
        n = min((counts.get(t, 0) for t in lockstep), default=0)
        failed = write_error(path)
        if crc_damage:
            why = 'DAMAGED (the MCAP file fails its CRC check: %s)' % '; '.join(crc_damage)
        elif damage is not None:
            why = ('DAMAGED (metadata.yaml present, but the MCAP file cannot be read through '
                   'its index: %s)' % damage)
        elif failed is not None:
            why = 'NOT CLOSED (the writer stopped on a write error: %s)' % failed
        else:
            # Without a marker the cause is unknown: a kill, or an error that left none.
            why = ('NOT CLOSED (no metadata.yaml: the recorder was killed or stopped by an '
                   'error before closing the bag)')
        w('state:    %s; readable part scanned from the MCAP stream\n' % why)
        (err or sys.stderr).write('rosmotor: bag %s: %s; %d complete ticks readable\n'
                                  % (path, why, n))
        w('readable: %d complete ticks (sim time 0 .. %.6g s)%s\n'
          % (n, (n - 1) * dt if n else 0.0, '; stream ends with %s' % problem
             if problem else ''))
        w('topics:\n')
        for t in topics:
            w('  %-30s %-28s %8d\n' % (t.name, t.msgtype, counts.get(t.name, 0)))
    w('configuration:\n')
    w(''.join('  ' + line + '\n' for line in dump_yaml(
        cfg, default_flow_style=None).splitlines()))
    return code
