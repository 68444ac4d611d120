"""
Where the time goes: cProfile statistics grouped into the costs of a tick.

Builtins (struct, dict, len, ...) are charged to the category of their caller,
in proportion to the time spent under each caller; start-up (imports, node
creation) is set apart so that the shares are those of the running loop.
"""
import pstats

_TIME_FILES = ('rclpy/time_source.py', 'rclpy/time.py', 'rclpy/clock.py',
               'rosgraph_msgs/msg', 'builtin_interfaces/msg')

# (category, test on (file, function)); the first match wins.
CATEGORIES = (
    ('executor: spin_until_future_complete (C++ event queue, rcl take, dispatch)',
     lambda f, n: 'spin_once' in n or 'spin_until_future_complete' in n
     or 'rclpy/context.py' in f or 'rclpy/executors' in f or 'rclpy/task.py' in f
     or f.endswith('enum.py')),
    ('TimeSource: /clock of use_sim_time (Clock msg, set_ros_time_override)',
     lambda f, n: any(s in f for s in _TIME_FILES)),
    ('publish (rclpy publish, publish_raw)',
     lambda f, n: 'publish_raw' in n or 'rclpy/publisher.py' in f),
    ('CDR decode (rosmotor.wire.msgs)',
     lambda f, n: 'rosmotor/wire/msgs.py' in f and (
         n.startswith(('decode', '_get', '_body')) or n == 'stamp_of')),
    ('CDR encode (rosmotor.wire.msgs)', lambda f, n: 'rosmotor/wire/msgs.py' in f),
    ('core math: RK4, models, checks, noise',
     lambda f, n: f.startswith('<rk4') or 'rosmotor/core/' in f or 'rosmotor/observers/' in f),
    ("bag writing (rosmotor's MCAP writer, zstd)",
     lambda f, n: 'rosbags' in f or 'rosmotor/wire/bag/' in f or 'zstd' in f or 'mcap' in f),
    ('node logic: matching by stamp, spin loop, done checks',
     lambda f, n: 'rosmotor/nodes/' in f or 'rosmotor/bench/' in f),
    ('start-up: imports, node creation, shutdown',
     lambda f, n: 'importlib' in f or f.startswith('<frozen') or 'rclpy' in f
     or 'site-packages' in f or 'rosmotor/' in f or 'lib/python3' in f),
)
STARTUP = CATEGORIES[-1][0]
OTHER = 'other'


def _category(func):
    f, _, n = func
    f = f.replace('\\', '/')
    for name, test in CATEGORIES:
        if test(f, n):
            return name
    return None


def breakdown(path):
    """
    Seconds per category of the cProfile statistics in ``path``.

    Returns
    -------
    dict
        ``{category: seconds}``, start-up included under its own name.
    """
    st = pstats.Stats(path).stats
    out = {}
    cache = {}

    def cat(func, depth=0):
        if func in cache:
            return cache[func]
        c = _category(func)
        if c is None and func[0] == '~' and depth < 3:
            c = None  # a builtin: charged to its callers below
        cache[func] = c
        return c

    for func, (cc, nc, tt, ct, callers) in st.items():
        c = cat(func)
        if c is not None:
            out[c] = out.get(c, 0.0) + tt
            continue
        # Builtin or unknown: split by caller.
        spent = 0.0
        for caller, data in callers.items():
            share = data[2]
            cc_ = cat(caller) or OTHER
            out[cc_] = out.get(cc_, 0.0) + share
            spent += share
        if tt > spent:
            out[OTHER] = out.get(OTHER, 0.0) + (tt - spent)
    return out


def shares(path, us_per_tick):
    """
    Rows ``(category, share of the loop, us per tick)`` sorted by cost.

    The shares are those of the profiled run; ``us_per_tick`` (measured
    without the profiler) scales them to time per tick.
    """
    b = breakdown(path)
    b.pop(STARTUP, None)
    total = sum(b.values()) or 1.0
    rows = [(c, v / total, us_per_tick * v / total) for c, v in b.items()]
    return sorted(rows, key=lambda r: -r[1])


def top(path, n=12, within=None):
    """
    Functions with the most own time (``n`` of them): ``(name, seconds, calls)``.
    """
    st = pstats.Stats(path).stats
    rows = []
    for (f, line, name), (cc, nc, tt, ct, callers) in st.items():
        if within is not None and not within(f, name):
            continue
        short = f.replace('\\', '/').split('site-packages/')[-1].split('/work/main/')[-1]
        label = name if f == '~' else '%s:%d(%s)' % (short.split('main/')[-1], line, name)
        rows.append((label, tt, nc))
    return sorted(rows, key=lambda r: -r[1])[:n]


def profile_core(path, ticks=3000):
    """
    Profile :func:`rosmotor.bench.compute.core_per_tick` with cProfile into ``path``.
    """
    import cProfile

    from rosmotor.bench import compute
    prof = cProfile.Profile()
    prof.runcall(compute.core_per_tick, ticks)
    prof.dump_stats(path)
