"""
Compiling the models: numba, a cache keyed on the source, and the Python fallback.

The models and the steps are plain Python functions over floats. :func:`jitable`
lets compiled code call them (numba compiles them where they are called; Python
calls the function itself). :func:`compiled` turns a function that Python calls
(a component's step, the whole run) into its compiled form.

numba's own cache checks only the file of the function it caches, and freezes
the globals it reads: an edit to a model in another file would not be seen. So
every compiled function is cached in a folder named by a hash of the source
files of every function compiled into it (found by following the functions it
calls, their closures and the globals they read) and of the values of those
globals. An edit anywhere in that code gives a new folder, hence a fresh
compile. A cache folder that cannot be written is left for the next fallback
(another folder, then no cache), said once per command; a damaged entry (numba
cannot read it) is compiled anew and replaced, said in one line.

``ROSMOTOR_JIT=0`` (or ``NUMBA_DISABLE_JIT=1``) runs everything in Python, with
the same floats.
"""
import glob
import hashlib
import os
import re
import sys
import tempfile
import types
from typing import Any, Callable, Dict, List, Optional, Set, Tuple, Type


#: Set by each compiled function once it has found out whether numba compiles it.
_SAID: Set[str] = set()
_FILES: Dict[str, str] = {}


def jitable_inline(fn: Callable) -> Callable:
    """
    :func:`jitable`, and compiled into the body of each compiled caller (numba's inlining).

    For the few functions whose call, with its arrays passed field by field and
    their references counted, costs more than their body: an observer's step and the
    chain of a tick's observers (3 % of the paper tick's instructions). Each caller
    compiles longer, as numba types the body again at each call site. RK4 is not
    inlined: that saved 0.2 % of a tick and cost a third of every cold compile
    (BENCHMARKS.md).
    """
    return _mark(fn, 'always')


def jitable(fn: Callable) -> Callable:
    """
    Mark a plain function as callable from compiled code; returns ``fn`` itself.

    Marking a function twice is harmless (rosmotor marks the functions it is given).
    numba is imported only when something is compiled: until then the marks wait. A
    closure is named after what it closes over (:func:`distinct`).
    """
    return _mark(fn, 'never')


def _mark(fn: Callable, inline: str) -> Callable:
    # numba's register_jitable, once numba is imported; a closure named first.
    if fn not in _JITABLE:
        _JITABLE[fn] = True
        _name_closure(fn)
        _register(lambda numba: numba.extending.register_jitable(inline=inline)(fn))
    return fn


def _name_closure(fn: Callable) -> None:
    # A closure of a factory (rosmotor's or a plugin's): its own name (see distinct).
    cells = getattr(fn, '__closure__', None)
    if not cells:
        return
    made_from = []
    for cell in cells:
        try:
            made_from.append(cell.cell_contents)
        except ValueError:      # an empty cell
            made_from.append(None)
    distinct(fn, *made_from)


def distinct(fn: Callable, *made_from: Any) -> Callable:
    """
    Name the closure ``fn`` after what it was made from; returns ``fn``.

    numba names a compiled function by its qualified name, a counter of the
    process that compiled it and its argument types. The closures of one
    factory (an RK4 per model, a step per observer) share a qualified name, so
    two of them compiled by different processes can get one name for two
    bodies; a process that loads both from the cache then links one in place of
    the other (numba issue 10486). Their qualified names here end in a hash of
    what they close over (the functions' qualified names, which are distinct
    in turn, and plain values): one name, one body. :func:`jitable` names the
    closures it marks so; call this for a closure compiled by itself.
    """
    text = ','.join(_made_from(m) for m in made_from)
    fn.__qualname__ = '%s_%s' % (fn.__qualname__,
                                 hashlib.sha256(text.encode()).hexdigest()[:12])
    return fn


def _made_from(obj: Any) -> str:
    obj = getattr(obj, 'py_func', obj)      # a dispatcher or Compiled: its function
    if isinstance(obj, tuple):
        return '(%s)' % ','.join(_made_from(o) for o in obj)
    if callable(obj):
        return '%s.%s' % (getattr(obj, '__module__', '?'),
                          getattr(obj, '__qualname__', type(obj).__qualname__))
    return repr(obj)


def compiled_as(impl: Callable[[Any], Any]) -> Callable[[Callable], Callable]:
    """
    Decorator: compiled code calls ``impl`` where Python calls the decorated function.

    For the few one-argument helpers whose fastest form in Python is not one
    numba compiles (a state as a list of floats: Python's arithmetic on floats
    is several times faster than on numpy's scalars). Both give the same floats.
    """
    def mark(fn: Callable) -> Callable:
        def typer(x: Any) -> Callable:
            return impl
        _register(lambda numba: numba.extending.overload(fn)(typer))
        return fn
    return mark


def stage_array(fn: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    """
    Decorator for ``fn(x, a)``: compiled code gets an array of ``len(a)`` floats on the stack.

    For a tuple ``a``, whose length is known when the caller is compiled, the
    array lives in the calling function's frame: it costs no allocation, and
    as it overlaps no other array the compiler may keep it in registers.
    Otherwise (``a`` an array) it is a new array as long as ``x``. Python calls
    ``fn`` itself. The values are left for the caller to write.
    """
    def mark(numba: Any) -> None:
        import numpy as np
        from numba.core import cgutils, types

        @numba.extending.intrinsic
        def stack_doubles(typingctx: Any, like: Any) -> Any:
            n = len(like)

            def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
                # In the entry block of the function compiled: one slot per call site.
                return cgutils.alloca_once(builder, context.get_value_type(types.float64),
                                           size=n)
            return types.CPointer(types.float64)(like), codegen

        def typer(x: Any, a: Any) -> Callable:
            # (numba wants the implementation's signature to be the typer's, annotations too.)
            if not isinstance(a, types.BaseTuple):
                def new_array(x: Any, a: Any) -> Any:
                    return np.empty(len(x))
                return new_array
            n = len(a)

            def on_stack(x: Any, a: Any) -> Any:
                return numba.carray(stack_doubles(a), n)
            return on_stack
        # Inlined where it is called, so that the array is in the caller's frame.
        numba.extending.overload(fn, inline='always')(typer)
    _register(mark)
    return fn


_JITABLE: Dict[Callable, bool] = {}
_PENDING: List[Callable[[Any], Any]] = []
_NUMBA: List[Any] = []
#: numba's types of tuples of floats and bools, by their classes (:func:`type_of`).
_TYPES: Dict[Tuple[type, ...], Any] = {}


def _register(mark: Callable[[Any], Any]) -> None:
    # ``mark(numba)`` now if numba is imported, else once it is.
    if _NUMBA:
        mark(_NUMBA[0])
    else:
        _PENDING.append(mark)


def _numba() -> Any:
    # numba, imported on first use, with the functions marked before registered.
    if not _NUMBA:
        import numba
        import numba.extending
        _NUMBA.append(numba)
        for mark in _PENDING:
            mark(numba)
        del _PENDING[:]
    return _NUMBA[0]


def jit_enabled() -> bool:
    """
    Whether compiled paths are used: ROSMOTOR_JIT is not 0 and NUMBA_DISABLE_JIT is not set.
    """
    if os.environ.get('ROSMOTOR_JIT', '1').strip().lower() in ('0', 'no', 'off', 'false'):
        return False
    return not getattr(_numba().config, 'DISABLE_JIT')


def type_of(value: Any) -> Any:
    """
    numba's type of ``value`` where compiled paths are used (else, or untypable, its class).

    Two parameter NamedTuples of one class may hold an int in one and a float in the
    other: numba compiles them apart, and so must a cache of compiled forms.
    """
    if jit_enabled():
        # numba types a float as float64 and a bool as boolean whatever their values,
        # so a tuple of them has the type of its class and its items' classes (numba's
        # typeof takes tens of microseconds on a NamedTuple, and every run asks).
        key = None
        if isinstance(value, tuple):
            key = (type(value),) + tuple(type(v) for v in value)
            if not all(c is float or c is bool for c in key[1:]):
                key = None
            elif key in _TYPES:
                return _TYPES[key]
        try:
            found = _numba().typeof(value)
        except ValueError:
            return type(value)
        if key is not None:
            _TYPES[key] = found
        return found
    return type(value)


def jit_errors() -> Tuple[Type[Exception], ...]:
    """
    What a first call of a compiled function raises when numba cannot compile it.
    """
    from numba.core.errors import NumbaError
    return (NumbaError,)


def say(line: str) -> None:
    """
    Print ``line`` on stderr once per process (the fallback notes).
    """
    if line not in _SAID:
        _SAID.add(line)
        print('rosmotor: %s' % line, file=sys.stderr, flush=True)


# -- the source a compiled function is built from ---------------------------


def _file_digest(path: str) -> str:
    if path not in _FILES:
        try:
            with open(path, 'rb') as f:
                _FILES[path] = hashlib.sha256(f.read()).hexdigest()
        except OSError:
            _FILES[path] = 'unreadable:' + path
    return _FILES[path]


def _names(code: types.CodeType) -> Set[str]:
    out = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            out |= _names(c)
    return out


def _visit(obj: Any, names: Set[str], seen: Set[int], parts: Set[str]) -> None:
    if id(obj) in seen:
        return
    seen.add(id(obj))
    py_func = getattr(obj, 'py_func', None)    # a numba dispatcher: its Python function
    if isinstance(py_func, types.FunctionType):
        obj = py_func
    if isinstance(obj, types.FunctionType):
        code = obj.__code__
        parts.add('file %s %s' % (code.co_filename, _file_digest(code.co_filename)))
        own = _names(code)
        for cell in obj.__closure__ or ():
            try:
                _visit(cell.cell_contents, own, seen, parts)
            except ValueError:     # an empty cell
                pass
        glb = obj.__globals__
        for name in sorted(own):
            if name in glb:
                _visit(glb[name], own, seen, parts)
        return
    if isinstance(obj, types.ModuleType):
        # A module a function reads an attribute of: the attributes named in the code.
        for name in sorted(names):
            if name in vars(obj):
                _visit(vars(obj)[name], names, seen, parts)
        return
    if isinstance(obj, type):
        module = sys.modules.get(obj.__module__)
        path = getattr(module, '__file__', None)
        if path and path.endswith('.py'):
            parts.add('file %s %s' % (path, _file_digest(path)))
        return
    if isinstance(obj, (bool, int, float, complex, str, bytes, tuple, frozenset)):
        parts.add('value %r' % (obj,))   # numba freezes a global's value into the code


def source_key(*roots: Any) -> str:
    """
    A hash of the source of every function ``roots`` compile in, and the values they read.

    ``roots`` are functions (followed through what they call, their closures
    and the globals they read) and other objects whose classes' source counts
    (the parameters' NamedTuples).
    """
    seen: Set[int] = set()
    parts: Set[str] = set()
    for r in roots:
        if isinstance(r, (types.FunctionType, type)) or hasattr(r, 'py_func'):
            _visit(r, set(), seen, parts)
        else:
            _visit(type(r), set(), seen, parts)
    # The helpers numba compiles from this file (stage_array, compiled_as) are in every entry.
    parts.add('file %s %s' % (__file__, _file_digest(__file__)))
    parts.add('numba %s, python %s' % (_numba().__version__, sys.version))
    return hashlib.sha256('\n'.join(sorted(parts)).encode()).hexdigest()[:20]


# -- the cache folder --------------------------------------------------------


def cache_base() -> str:
    """
    The folder of the compiled cache (ROSMOTOR_CACHE_DIR, else ~/.cache/rosmotor/jit).
    """
    base = os.environ.get('ROSMOTOR_CACHE_DIR') or os.path.join(
        os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache'),
        'rosmotor')
    return os.path.join(base, 'jit')


def _writable(folder: str) -> Optional[str]:
    # None if ``folder`` can hold cache files, else why not.
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as e:
        return e.strerror or str(e)
    return None


_FOLDER: Dict[str, Optional[str]] = {}
_ROOT: List[Optional[str]] = []


def cache_root() -> Optional[str]:
    """
    The folder compiled code is cached in: :func:`cache_base`, else a temporary one, else None.

    Found once per process, and said in one line when it is not :func:`cache_base`. A
    command that forks workers asks first, so that they inherit the answer and the line
    is said once for the command, not once a worker.
    """
    if _ROOT:
        return _ROOT[0]
    tried = []
    out = None
    for base in (cache_base(), os.path.join(tempfile.gettempdir(),
                                            'rosmotor-jit-%d' % os.getuid())):
        why = _writable(base)
        if why is None:
            out = base
            break
        tried.append('%s (%s)' % (base, why))
    if tried:
        say('compiled cache %s cannot be written; %s' % (
            ', '.join(tried), 'using %s' % out if out else 'compiling without a cache'))
    _ROOT.append(out)
    return out


def _cache_folder(key: str) -> Optional[str]:
    # The folder of the entry ``key`` under the cache root; None: no cache.
    if key not in _FOLDER:
        root = cache_root()
        folder = None if root is None else os.path.join(root, key)
        why = None if folder is None else _writable(folder)
        if why is not None:
            say('compiled cache %s cannot be written (%s); compiling without a cache'
                % (folder, why))
            folder = None
        _FOLDER[key] = folder
    return _FOLDER[key]


def _dispatcher(fn: Callable, folder: Optional[str]) -> Any:
    # numba reads CACHE_DIR when it sets up a function's cache.
    numba = _numba()
    if folder is None:
        return numba.njit(fn)
    # (numba.config's settings are set at import: read and set by name.)
    old = getattr(numba.config, 'CACHE_DIR')
    setattr(numba.config, 'CACHE_DIR', folder)
    try:
        return numba.njit(cache=True)(fn)
    finally:
        setattr(numba.config, 'CACHE_DIR', old)


class Compiled:
    """
    ``fn`` compiled by numba (cached by its source), or ``fn`` itself where numba refuses.

    Call it as ``fn``. Its first call compiles (or loads the cache); if numba
    cannot compile ``fn``, it says so in one line naming ``what`` and numba's
    reason, and runs ``fn`` in Python from then on. A cache that cannot be read
    is dropped, in one line, and the call compiled without it.

    Parameters
    ----------
    fn : callable
        A plain function (its callees :func:`jitable`).
    what : str
        What it is, for the fallback line (``observer hg_observer``).
    extra : tuple
        Objects whose classes' source the compiled code depends on (parameters).
    on_refuse : callable, optional
        Called with numba's reason instead of the line (to name a culprit instead);
        it may return what runs in place of ``fn`` from then on (None: ``fn``).
    fixed_types : bool
        Every call passes arguments of the types of the first (a node's step, each
        tick with its own arrays and parameters): after the first call, calls go to
        the compiled code of that signature without numba's typing of the arguments.
    """

    def __init__(self, fn: Callable, what: str, extra: Tuple[Any, ...] = (),
                 on_refuse: Optional[Callable[[str], Optional[Callable]]] = None,
                 fixed_types: bool = False):
        self.py_func = fn
        self.what = what
        self.on_refuse = on_refuse
        self.fixed_types = fixed_types
        self.key = source_key(fn, *extra)
        self.reason: Optional[str] = None
        self.fn: Callable = fn
        self._first = jit_enabled()
        self._folder: Optional[str] = None
        if self._first:
            self._folder = _cache_folder(self.key)
            self.fn = _dispatcher(fn, self._folder)

    @property
    def is_compiled(self) -> bool:
        """
        Whether calls run compiled code (False before the first call finds out, or in Python).
        """
        return self.fn is not self.py_func and not self._first and self.reason is None

    def __call__(self, *args: Any) -> Any:
        if not self._first:
            return self.fn(*args)
        out = self._first_call(args)
        dispatcher: Any = self.fn
        if self.fixed_types and self.is_compiled and len(dispatcher.signatures) == 1:
            # numba types every argument of every call (a NamedTuple takes it
            # microseconds); these calls keep their types: call the compiled code itself.
            self.fn = dispatcher.get_overload(dispatcher.signatures[0])
        return out

    def _first_call(self, args: Tuple[Any, ...]) -> Any:
        self._first = False
        errors = jit_errors()
        try:
            return self.fn(*args)
        except errors as e:
            self.fallback(e)
        except Exception as e:  # noqa: B902 - anything from the cache: retry without it
            if self._folder is None:
                raise
            if _from_cache(e) and _drop_entry(self._folder):
                return self._replace(args, e)
            retry = _numba().njit(self.py_func)
            try:
                out = retry(*args)
            except errors as e2:
                self.fallback(e2)
                return self.fn(*args)
            except Exception:  # noqa: B902 - not the cache: the function's own error
                raise e
            say('compiled cache of %s cannot be read (%s: %s); compiling without it'
                % (self.what, type(e).__name__, _first_line(e)))
            self.fn = retry
            return out
        return self.fn(*args)

    def _replace(self, args: Tuple[Any, ...], damaged: Exception) -> Any:
        # The entry that could not be read is gone: compile into a new one, said once.
        retry = _dispatcher(self.py_func, self._folder)
        try:
            out = retry(*args)
        except jit_errors() as e:
            self.fallback(e)
            return self.fn(*args)
        if not _REPAIRED:
            _REPAIRED.append(self._folder)
            say('compiled cache %s cannot be read (%s: %s); its damaged entries are compiled '
                'anew and replaced' % (os.path.dirname(self._folder or ''),
                                       type(damaged).__name__, _first_line(damaged)))
        self.fn = retry
        return out

    def fallback(self, e: Exception) -> None:
        """
        Run in Python from now on, and say why once.
        """
        self.reason = _reason(e)
        self.fn = self.py_func
        self._first = False
        if self.on_refuse is not None:
            self.fn = self.on_refuse(self.reason) or self.py_func
        else:
            say('%s runs in Python: numba cannot compile it (%s)' % (self.what, self.reason))


#: The first entry of this process found damaged and replaced (said once).
_REPAIRED: List[Optional[str]] = []


def _first_line(e: BaseException) -> str:
    return str(e).splitlines()[0] if str(e) else ''


def _from_cache(e: BaseException) -> bool:
    # Whether numba raised ``e`` while it read its cache (an entry truncated or overwritten).
    tb = e.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename.endswith(os.path.join('numba', 'core',
                                                                'caching.py')):
            return True
        tb = tb.tb_next
    return False


def _drop_entry(folder: str) -> bool:
    """
    Remove the cache entry in ``folder`` (numba's index and data files); True if it is gone.

    The folder is named by the hash of everything compiled into the entry, so nothing
    else lives in it.
    """
    try:
        for f in glob.glob(os.path.join(glob.escape(folder), '**', '*.nb[ic]'),
                           recursive=True):
            os.remove(f)
    except OSError:
        return False
    return True


#: Where numba's message nests the error of a function called from the one compiled.
_NESTED = 'Rejected as the implementation raised a specific error:'
#: numba's lines around the reason: the stage that failed, where, the source.
_WRAPPER = re.compile(r'^(\w+Error: )?Failed in |^During:|^File |^\^|^raised from |^<source')


def _reason(e: Exception) -> str:
    """
    numba's reason, from its innermost error (a function it calls, it calls, ...), one line.

    numba wraps the error of a called function in its caller's (``No implementation
    of function ... found for signature``) as often as calls nest; the root cause is
    the innermost. Memory addresses are left out: the line is the same every run.
    """
    text = str(e).rsplit(_NESTED, 1)[-1]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    reason = None
    for i, ln in enumerate(lines):
        if not _WRAPPER.match(ln):
            reason = ln
            if ln.endswith('found for signature:') and i + 1 < len(lines) \
                    and lines[i + 1].startswith('>>>'):
                reason = '%s %s' % (ln, lines[i + 1][3:].strip())
            break
    if reason is None:
        reason = lines[0] if lines else type(e).__name__
    return re.sub(r' at 0x[0-9a-fA-F]+', '', reason)
