"""
Integrators, kept apart from the models.

A model is ``f(t, x, u, params) -> dx`` with ``x`` and ``dx`` tuples of equal
length and ``u`` the tuple of inputs held over the step (zero-order hold). The
tuple elements may be floats or numpy arrays of one shape (a batch).
"""
import ast
import copy
import hashlib
import inspect
import math
import operator
import os
import sys
import textwrap
import types

from rosmotor.core.ops import SCALAR

_RK4 = {}


def _rk4_source(n):
    """
    Straight-line classic RK4 for states of length ``n`` (no per-element loops).
    """
    def names(prefix):
        return ['%s%d' % (prefix, i) for i in range(n)]

    def tup(items):
        return '(' + ', '.join(items) + (',)' if n == 1 else ')')

    def lhs(items):
        return ', '.join(items) + (',' if n == 1 else '')

    x, k1, k2, k3, k4 = names('x'), names('a'), names('b'), names('c'), names('d')
    stage = [(k1, 't', x, None), (k2, 't + h2', x, ('h2', k1)),
             (k3, 't + h2', x, ('h2', k2)), (k4, 't + h', x, ('h', k3))]
    src = ['def rk4_%d(f, t0, x, u, params, dt, substeps):' % n,
           '    h = dt / substeps',
           '    h2 = 0.5 * h',
           '    h6 = h / 6.0',
           '    %s = x' % lhs(x),
           '    for i in range(substeps):',
           '        t = t0 + i * h']
    for out, t, base, incr in stage:
        arg = tup(base) if incr is None else tup(
            '%s + %s * %s' % (xi, incr[0], ki) for xi, ki in zip(base, incr[1]))
        src.append('        %s = f(%s, %s, u, params)' % (lhs(out), t, arg))
    for i in range(n):
        src.append('        x{0} = x{0} + h6 * (a{0} + 2.0 * b{0} + 2.0 * c{0} + d{0})'.format(i))
    src.append('    return %s' % tup(x))
    return '\n'.join(src)


def _rk4_for(n):
    fn = _RK4.get(n)
    if fn is None:
        namespace = {}
        exec(compile(_rk4_source(n), '<rk4_%d>' % n, 'exec'), namespace)
        fn = _RK4[n] = namespace['rk4_%d' % n]
    return fn


def rk4(f, t0, x, u, params, dt, substeps):
    """
    Integrate ``f`` over [t0, t0 + dt] by ``substeps`` classic RK4 steps.

    Each step is ``x + h/6 (k1 + 2 k2 + 2 k3 + k4)`` with the stages evaluated
    at ``x + h/2 k1``, ``x + h/2 k2`` and ``x + h k3``. The loop body is
    generated once per state length as straight-line code (the hot path of
    every node), which gives the same floating-point operations as the
    textbook loop over components. A model written as straight-line code
    (assignments and a returned tuple, as every model of rosmotor.core) is
    inlined from its own source into that code, once per model and state
    length, with the same operations in the same order; any other model (a
    plugin's, say) is called at each stage.

    Parameters
    ----------
    f : callable
        Model ``f(t, x, u, params)`` returning a tuple like ``x``.
    t0 : float
        Start of the interval.
    x : tuple
        State at ``t0``.
    u : tuple
        Inputs held constant over the interval.
    params : object
        Passed to ``f`` unchanged.
    dt : float
        Length of the interval.
    substeps : int
        Number of RK4 steps of length ``h = dt / substeps``.

    Returns
    -------
    tuple
        State at ``t0 + dt``.
    """
    n, m = len(x), len(u)
    if getattr(params, 'ops', None) is SCALAR:
        fast = _jit_for(f, n, m)
        if fast is not None:
            try:
                return fast(t0, x, u, params, dt, substeps)
            except jit_errors():
                _JIT[(f, n, m)] = None
    fused = _fused_for(f, n, m)
    if fused is not None:
        return fused(t0, x, u, params, dt, substeps)
    return _rk4_for(len(x))(f, t0, tuple(x), u, params, dt, substeps)


def stepper(f, params, dt, substeps, n, m):
    """
    ``step(t0, x, u)``, equal to ``rk4(f, t0, x, u, params, dt, substeps)``.

    For a component that integrates the same model with the same parameters
    every tick (a node's hot path): the path (compiled, fused or generic) and
    the parameters the compiled code reads are looked up once, here, instead
    of at each call. ``params`` must not change afterwards.

    Parameters
    ----------
    f : callable
        Model ``f(t, x, u, params)``.
    params : object
        Passed to ``f``; fixed for the life of the stepper.
    dt : float
        Length of each interval.
    substeps : int
        RK4 steps per interval.
    n, m : int
        Lengths of the state and of the inputs.

    Returns
    -------
    callable
        ``step(t0, x, u) -> x`` with ``x`` and ``u`` tuples.
    """
    flags = flags_of(f, n, m, params) if getattr(params, 'ops', None) is SCALAR else ()
    if getattr(params, 'ops', None) is SCALAR and _jit_for(f, n, m, flags) is not None:
        compiled, names = _JIT_COMPILED[(f, n, m) + flags]
        args = tuple(getattr(params, a) for a in names)
        errors = jit_errors()
        live = [compiled]

        def step(t0, x, u):
            c = live[0]
            if c is not None:
                try:
                    return c(t0, x, u, *args, dt, substeps)
                except errors:
                    live[0] = None   # rk4 now takes the Python path
            return rk4(f, t0, x, u, params, dt, substeps)
        return step

    def step(t0, x, u):
        return rk4(f, t0, x, u, params, dt, substeps)
    return step


# -- the fused path: the model's own body inlined into the RK4 stages --------
#
# For a model written as straight-line code (assignments and one return of a
# tuple, the form of every model in rosmotor.core), the RK4 of its state length
# is generated with the model body inlined into each of the four stages:
# ``x[i]`` and ``u[i]`` become local names, ``p.name`` and ``p.ops.name`` are
# read once per call, and calls to straight-line functions of the same module
# that take the parameters are inlined as well. The floating-point operations,
# their operands and their order are those of the model called by the generic
# RK4, so the results are identical; any construct outside this form leaves the
# model on the generic path.

_FUSED = {}
_PRE = '_rk_'


class _NotFusable(Exception):
    pass


def _model_ast(fn):
    code = getattr(fn, '__code__', None)
    if code is None or code.co_flags & 0x0C or fn.__defaults__ or fn.__kwdefaults__:
        raise _NotFusable('not a plain function')
    if fn.__closure__:
        raise _NotFusable('a closure')
    try:
        src = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError) as e:
        raise _NotFusable(str(e))
    tree = ast.parse(src)
    node = tree.body[0]
    if not isinstance(node, ast.FunctionDef) or node.decorator_list:
        raise _NotFusable('not a plain def')
    a = node.args
    if a.vararg or a.kwarg or a.kwonlyargs or a.posonlyargs or a.defaults:
        raise _NotFusable('arguments')
    body = list(node.body)
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        body = body[1:]
    if not body or not isinstance(body[-1], ast.Return) or body[-1].value is None:
        raise _NotFusable('no final return')
    for st in body[:-1]:
        if not (isinstance(st, ast.Assign) and len(st.targets) == 1):
            raise _NotFusable('not straight-line')
    return [x.arg for x in a.args], body


class _Inliner:
    """
    Inlines one model (and its same-module callees) into straight-line statements.
    """

    def __init__(self, glb):
        self.glb = glb
        self.attrs = {}          # ('P', name) / ('O', name) -> local name
        self.depth = 0
        self.count = 0
        self.out = []

    def local(self, kind, name):
        key = (kind, name)
        if key not in self.attrs:
            self.attrs[key] = '%s%s_%s' % (_PRE, kind, name)
        return self.attrs[key]

    def inline(self, fn, env):
        """
        Append ``fn``'s body to ``self.out``; return its returned expression.

        ``env`` maps argument names to ``('vec', [ast...])``, ``('expr', ast)``
        or ``('params',)``.
        """
        if fn.__globals__ is not self.glb:
            raise _NotFusable('another module')
        names, body = _model_ast(fn)
        if len(names) != len(env):
            raise _NotFusable('arity')
        env = dict(zip(names, env))
        self.depth += 1
        prefix = '_m%d_' % self.depth
        locals_ = {}
        for st in body[:-1]:
            self.assign(st.targets[0], st.value, env, locals_, prefix)
        ret = self.expr(body[-1].value, env, locals_)
        self.depth -= 1
        return ret

    def assign(self, target, value, env, locals_, prefix):
        # x unpacked: xh1, ..., = x
        if (isinstance(value, ast.Name) and value.id in env and env[value.id][0] == 'vec'):
            elems = env[value.id][1]
            if not isinstance(target, ast.Tuple) or len(target.elts) != len(elems):
                raise _NotFusable('unpacking')
            for t, e in zip(target.elts, elems):
                self.bind(t, e, locals_, prefix)
            return
        # ops = p.ops
        if (isinstance(value, ast.Attribute) and value.attr == 'ops'
                and isinstance(value.value, ast.Name) and value.value.id in env
                and env[value.value.id][0] == 'params'):
            if not isinstance(target, ast.Name):
                raise _NotFusable('ops alias')
            locals_[target.id] = ('ops',)
            return
        # a call of a same-module model taking the parameters
        callee = self.callee(value, env, locals_)
        if callee is not None:
            fn, args = callee
            ret = self.inline(fn, args)
            if isinstance(target, ast.Tuple):
                if not isinstance(ret, ast.Tuple) or len(ret.elts) != len(target.elts):
                    raise _NotFusable('callee result')
                for t, e in zip(target.elts, ret.elts):
                    self.bind(t, e, locals_, prefix)
            else:
                if isinstance(ret, ast.Tuple):
                    raise _NotFusable('callee tuple kept whole')
                self.bind(target, ret, locals_, prefix)
            return
        if isinstance(target, ast.Tuple):
            if not isinstance(value, ast.Tuple) or len(value.elts) != len(target.elts):
                raise _NotFusable('tuple assignment')
            # a, b = p.k1, p.vartheta: every right-hand side first, then the
            # names (each binding is a new name, so none is overwritten).
            vals = [self.expr(v, env, locals_) for v in value.elts]
            for t, e in zip(target.elts, vals):
                self.bind(t, e, locals_, prefix)
            return
        self.bind(target, self.expr(value, env, locals_), locals_, prefix)

    def bind(self, target, value, locals_, prefix):
        # Every binding gets a name of its own (a name is never reassigned in a
        # stage), so a plain name on the right is an alias and emits nothing.
        if not isinstance(target, ast.Name):
            raise _NotFusable('assignment target')
        if isinstance(value, ast.Name):
            locals_[target.id] = ('name', value.id)
            return
        self.count += 1
        name = '%s%s_%d' % (prefix, target.id, self.count)
        self.out.append(ast.Assign([ast.Name(name, ast.Store())], value))
        locals_[target.id] = ('name', name)

    def model_callee(self, value, env, locals_):
        """
        The same-module function ``value`` calls with the parameters, else None.
        """
        if not (isinstance(value, ast.Call) and isinstance(value.func, ast.Name)
                and not value.keywords):
            return None
        name = value.func.id
        if name in env or name in locals_:
            return None
        fn = self.glb.get(name)
        if not isinstance(fn, types.FunctionType):
            return None
        for a in value.args:
            if isinstance(a, ast.Name) and a.id in env and env[a.id][0] == 'params':
                return fn
        return None

    def callee(self, value, env, locals_):
        fn = self.model_callee(value, env, locals_)
        if fn is None:
            return None
        args = []
        for a in value.args:
            if isinstance(a, ast.Name) and a.id in env and env[a.id][0] in ('vec', 'params'):
                args.append(env[a.id])
            elif isinstance(a, ast.Starred):
                raise _NotFusable('starred argument')
            elif isinstance(a, ast.Tuple):
                # A tuple written out, (x[0], x[1]): the callee sees a vector.
                args.append(('vec', [self.operand(el, env, locals_) for el in a.elts]))
            else:
                e = self.expr(a, env, locals_)
                if isinstance(e, ast.Name):
                    args.append(('expr', e))
                    continue
                self.count += 1
                tmp = '_a%d_%d' % (self.depth, self.count)
                self.out.append(ast.Assign([ast.Name(tmp, ast.Store())], e))
                args.append(('expr', ast.Name(tmp, ast.Load())))
        return fn, args

    def operand(self, node, env, locals_):
        # ``node`` as a name or a constant, bound to a new name if it is neither.
        e = self.expr(node, env, locals_)
        if isinstance(e, (ast.Name, ast.Constant)):
            return e
        self.count += 1
        tmp = '_a%d_%d' % (self.depth, self.count)
        self.out.append(ast.Assign([ast.Name(tmp, ast.Store())], e))
        return ast.Name(tmp, ast.Load())

    def expr(self, node, env, locals_):
        inl = self

        class T(ast.NodeTransformer):
            def visit_Name(self, n):
                if n.id in locals_:
                    b = locals_[n.id]
                    if b[0] != 'name':
                        raise _NotFusable('ops alias used as a value')
                    return ast.Name(b[1], ast.Load())
                if n.id in env:
                    b = env[n.id]
                    if b[0] != 'expr':
                        raise _NotFusable('vector or parameters used as a value')
                    return b[1]
                if n.id.startswith(_PRE) or n.id.startswith('_m') or n.id.startswith('_a'):
                    raise _NotFusable('name clash')
                return n

            def visit_Subscript(self, n):
                v = n.value
                if isinstance(v, ast.Name) and v.id in env and env[v.id][0] == 'vec':
                    if not (isinstance(n.slice, ast.Constant) and type(n.slice.value) is int):
                        raise _NotFusable('non-constant index')
                    elems = env[v.id][1]
                    i = n.slice.value
                    if not -len(elems) <= i < len(elems):
                        raise _NotFusable('index out of range')
                    return elems[i]
                return self.generic_visit(n)

            def visit_Attribute(self, n):
                v = n.value
                if isinstance(v, ast.Name) and v.id in env and env[v.id][0] == 'params':
                    if n.attr == 'ops':
                        raise _NotFusable('ops used as a value')
                    return ast.Name(inl.local('P', n.attr), ast.Load())
                if (isinstance(v, ast.Attribute) and v.attr == 'ops'
                        and isinstance(v.value, ast.Name) and v.value.id in env
                        and env[v.value.id][0] == 'params'):
                    return ast.Name(inl.local('O', n.attr), ast.Load())
                if isinstance(v, ast.Name) and locals_.get(v.id, ('',))[0] == 'ops':
                    return ast.Name(inl.local('O', n.attr), ast.Load())
                return self.generic_visit(n)

            def visit_Call(self, n):
                if inl.model_callee(n, env, locals_) is not None:
                    raise _NotFusable('model call inside an expression')
                return self.generic_visit(n)

            def visit_Lambda(self, n):
                raise _NotFusable('lambda')

            visit_NamedExpr = visit_ListComp = visit_GeneratorExp = visit_Lambda
            visit_SetComp = visit_DictComp = visit_Await = visit_Yield = visit_Lambda

        return T().visit(copy.deepcopy(node))


def _fused_parts(f, n, m):
    # ((kind, attr), local) pairs read from the parameters, the preamble, the loop.
    names, _ = _model_ast(f)
    if len(names) != 4:
        raise _NotFusable('not f(t, x, u, p)')
    inl = _Inliner(f.__globals__)

    def nm(prefix, count):
        return ['%s%s%d' % (_PRE, prefix, i) for i in range(count)]

    x, s, uu = nm('x', n), nm('s', n), nm('u', m)
    ks = [nm('a', n), nm('b', n), nm('c', n), nm('d', n)]
    load = lambda v: ast.Name(v, ast.Load())  # noqa: E731
    stages = []
    for j, (tname, incr) in enumerate(((None, None), ('h2', 0), ('h2', 1), ('h', 2))):
        inl.out = []
        if incr is None:
            elems = [load(v) for v in x]
        else:
            for xi, si, ki in zip(x, s, ks[incr]):
                line = '%s = %s + %s%s * %s' % (si, xi, _PRE, tname, ki)
                inl.out.append(ast.parse(line).body[0])
            elems = [load(v) for v in s]
        t = ast.parse(_PRE + 't' if tname is None else '%st + %s%s' % (_PRE, _PRE, tname),
                      mode='eval').body
        env = [('expr', t), ('vec', elems), ('vec', [load(v) for v in uu]), ('params',)]
        ret = inl.inline(f, env)
        if not isinstance(ret, ast.Tuple) or len(ret.elts) != n:
            raise _NotFusable('result is not a tuple of the state length')
        for k, e in zip(ks[j], ret.elts):
            inl.out.append(ast.Assign([ast.Name(k, ast.Store())], e))
        stages.append(inl.out)
    attrs = sorted(inl.attrs.items())
    body = ['    for %si in range(substeps):' % _PRE,
            '        %st = t0 + %si * %sh' % (_PRE, _PRE, _PRE)]
    for st in stages:
        for a in st:
            body.append('        ' + ast.unparse(ast.fix_missing_locations(a)))
    for i in range(n):
        body.append('        {p}x{0} = {p}x{0} + {p}h6 * ({p}a{0} + 2.0 * {p}b{0} + 2.0 * '
                    '{p}c{0} + {p}d{0})'.format(i, p=_PRE))
    body.append('    return (%s)' % ', '.join(x + ['']))
    head = ['    %sh = dt / substeps' % _PRE,
            '    %sh2 = 0.5 * %sh' % (_PRE, _PRE),
            '    %sh6 = %sh / 6.0' % (_PRE, _PRE),
            '    %s = x' % ', '.join(x + ['']),
            '    %s = u' % ', '.join(uu + [''])]
    return attrs, head, body


def _fused_source(f, n, m):
    """
    Source of the RK4 of ``f`` fused with its body, for ``n`` states and ``m`` inputs.

    The parameters and the ops are read from ``params`` once per call.
    """
    attrs, head, body = _fused_parts(f, n, m)
    src = ['def fused(t0, x, u, params, dt, substeps):'] + head
    for (kind, attr), local in attrs:
        src.append('    %s = params.%s%s' % (local, 'ops.' if kind == 'O' else '', attr))
    return '\n'.join(src + body)


def _fused_for(f, n, m):
    key = (f, n, m)
    try:
        return _FUSED[key]
    except KeyError:
        pass
    try:
        src = _fused_source(f, n, m)
        namespace = dict(f.__globals__)
        exec(compile(src, '<rk4 %s>' % getattr(f, '__qualname__', '?'), 'exec'), namespace)
        fn = namespace['fused']
    except (_NotFusable, SyntaxError):
        fn = None
    _FUSED[key] = fn
    return fn


# -- the compiled path: the same fused source, compiled by numba -------------
#
# With parameters of the scalar ops (``params.ops is SCALAR``), the fused
# source above is compiled by numba when numba is installed: the parameters
# become arguments, the ops their numba equivalents (``math`` functions, and
# rosmotor.core.ops' own functions compiled). The source is written to a cache
# directory and imported from there, so numba caches the machine code next to
# it and a process that finds the cache starts without compiling. Set
# ROSMOTOR_JIT=0 to stay on the Python paths.

_JIT = {}
# (compiled function, names of the parameters it reads) of each wrapper in _JIT.
_JIT_COMPILED = {}


def jit_errors():
    """
    What a first call of a compiled function may raise when numba cannot compile it.
    """
    import numba.core.errors
    return (numba.core.errors.NumbaError,)


_JIT_BUILTINS = {'range', 'abs'}


def jit_enabled():
    """
    Whether compiled paths are used: numba is installed and ROSMOTOR_JIT is not 0.
    """
    if os.environ.get('ROSMOTOR_JIT', '1').strip().lower() in ('0', 'no', 'off', 'false'):
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _jit_cache_dir():
    base = os.environ.get('ROSMOTOR_CACHE_DIR') or os.path.join(
        os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache'),
        'rosmotor')
    return os.path.join(base, 'jit')


def _jit_op(name, fn):
    # The numba spelling of one function of SCALAR.
    if fn is abs:
        return 'abs'
    mod = getattr(fn, '__module__', None)
    if mod == 'math' and getattr(math, fn.__name__, None) is fn:
        return 'math.' + fn.__name__
    if isinstance(fn, types.FunctionType) and fn.__closure__ is None:
        return 'numba.njit(cache=True)(importlib.import_module(%r).%s)' % (mod, fn.__qualname__)
    raise _NotFusable('op %s' % name)


def _jit_check(lines, args):
    # Every name the function reads is its own, an op or a builtin.
    tree = ast.parse('\n'.join(lines))
    stored = set(args)
    loaded = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            (stored if isinstance(node.ctx, ast.Store) else loaded).add(node.id)
    free = loaded - stored
    free = {v for v in free if not v.startswith(_PRE + 'O_')}
    if not free <= _JIT_BUILTINS:
        raise _NotFusable('globals %s' % sorted(free - _JIT_BUILTINS))


def _baked(attrs, flags):
    # The parameter locals taken as arguments, and the lines that bind the flags
    # (parameters given as constants: numba then compiles their branches away).
    flags = dict(flags)
    args, lines = [], []
    for (kind, attr), local in attrs:
        if kind != 'P':
            continue
        if attr in flags:
            lines.append('    %s = %r' % (local, bool(flags[attr])))
        else:
            args.append((attr, local))
    return args, lines


def flags_of(f, n, m, params):
    """
    The flags (boolean parameters) of ``params`` that the RK4 of ``f`` reads.

    Given to :func:`jit_parts` as constants, they specialise the compiled
    code: a branch on a flag is compiled away, and with it, say, a
    transcendental call whose argument the branch made stage-dependent.
    """
    key = (f, n, m)
    if key not in _PARAM_NAMES:
        try:
            _PARAM_NAMES[key] = jit_parts(f, n, m)[0]
        except ValueError:
            _PARAM_NAMES[key] = ()
    return tuple((a, getattr(params, a)) for a in _PARAM_NAMES[key]
                 if isinstance(getattr(params, a, None), bool))


# The parameter attributes each model's RK4 reads, by (model, n, m).
_PARAM_NAMES = {}


def jit_parts(f, n, m, name='fused', flags=()):
    """
    The compiled RK4 of ``f`` as source parts, for code that calls it compiled.

    Returns ``(params, ops, lines)``: the parameter attributes the function
    takes as arguments (after ``t0, x, u`` and before ``dt, substeps``), the
    module-level lines that bind the ops it uses, and the lines of ``def
    name(t0, x, u, *params, dt, substeps)``. ``flags`` are ``(attribute,
    bool)`` pairs compiled in as constants instead of taken as arguments.

    Raises
    ------
    ValueError
        If the model is not straight-line code or uses what numba cannot compile.
    """
    try:
        attrs, head, body = _fused_parts(f, n, m)
        args, consts = _baked(attrs, flags)
        p_locals = [local for _, local in args]
        lines = ['def %s(t0, x, u, %sdt, substeps):' % (name, ''.join(v + ', ' for v in p_locals))]
        lines += consts + head + body
        _jit_check(lines, ['t0', 'x', 'u', 'dt', 'substeps'] + p_locals)
        ops = _jit_ops(attrs)
    except (_NotFusable, SyntaxError) as e:
        raise ValueError(str(e))
    return [attr for attr, _ in args], ops, lines


def jit_function_parts(fn, arity, name):
    """
    A straight-line function of the models (an output map, the control law) as source parts.

    ``arity`` gives, per argument of ``fn``, the length of a tuple argument, 0
    for a number, or None for the parameters. The compiled function takes
    the numbers and the tuples' elements one by one, in ``fn``'s argument
    order, then the parameter attributes it reads; it returns what ``fn``
    returns, computed by the same operations in the same order.

    Returns
    -------
    tuple
        ``(params, ops, lines)`` as :func:`jit_parts`.

    Raises
    ------
    ValueError
        If ``fn`` is not straight-line code or uses what numba cannot compile.
    """
    try:
        names, _ = _model_ast(fn)
        if len(names) != len(arity):
            raise _NotFusable('arity')
        inl = _Inliner(fn.__globals__)
        env, args = [], []
        for a, k in zip(names, arity):
            if k is None:
                env.append(('params',))
            elif k == 0:
                args.append('%sv_%s' % (_PRE, a))
                env.append(('expr', ast.Name(args[-1], ast.Load())))
            else:
                elems = ['%sv_%s%d' % (_PRE, a, i) for i in range(k)]
                args += elems
                env.append(('vec', [ast.Name(v, ast.Load()) for v in elems]))
        ret = inl.inline(fn, env)
        attrs = sorted(inl.attrs.items())
        p_locals = [local for (kind, _), local in attrs if kind == 'P']
        lines = ['def %s(%s):' % (name, ', '.join(args + p_locals))]
        lines += ['    ' + ast.unparse(ast.fix_missing_locations(a)) for a in inl.out]
        lines.append('    return ' + ast.unparse(ast.fix_missing_locations(ret)))
        _jit_check(lines, args + p_locals)
        ops = _jit_ops(attrs)
    except (_NotFusable, SyntaxError) as e:
        raise ValueError(str(e))
    return [attr for (kind, attr), _ in attrs if kind == 'P'], ops, lines


def _jit_ops(attrs):
    return ['%s = %s' % (local, _jit_op(attr, getattr(SCALAR, attr)))
            for (kind, attr), local in attrs if kind == 'O']


def jit_module(doc, ops, functions):
    """
    Source of a module of numba functions (cached): ``functions`` are lists of lines.
    """
    pre = ['"""%s, generated by rosmotor: do not edit."""' % doc,
           'import importlib', 'import math', '', 'import numba', '']
    pre += sorted(set(ops))
    for lines in functions:
        pre += ['', '', '@numba.njit(cache=True)'] + list(lines)
    return '\n'.join(pre) + '\n'


def _jit_source(f, n, m, flags=()):
    names, ops, lines = jit_parts(f, n, m, flags=flags)
    return names, jit_module('RK4 of %s.%s' % (f.__module__, f.__qualname__), ops, [lines])


def load_jit(src, prefix='rk4'):
    """
    Import a generated module ``src`` from the cache directory (numba caches beside it).
    """
    import importlib.util
    import numba
    digest = hashlib.sha1((numba.__version__ + '\n' + src).encode()).hexdigest()[:16]
    folder = _jit_cache_dir()
    path = os.path.join(folder, '%s_%s.py' % (prefix, digest))
    if not os.path.exists(path):
        os.makedirs(folder, exist_ok=True)
        tmp = '%s.%d.tmp' % (path, os.getpid())
        with open(tmp, 'w') as out:
            out.write(src)
        os.replace(tmp, path)
    name = '_rosmotor_jit_%s_%s' % (prefix, digest)
    mod = sys.modules.get(name)
    if mod is not None:
        return mod
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    # Registered before it runs: numba's cache finds the module by its name.
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _jit_load(src):
    return load_jit(src).fused


def _jit_wrapper(compiled, names):
    # rk4's call, with the parameters the model reads passed as numbers.
    if not names:
        def fn(t0, x, u, params, dt, substeps):
            return compiled(t0, tuple(x), tuple(u), dt, substeps)
    elif len(names) == 1:
        get = operator.attrgetter(names[0])

        def fn(t0, x, u, params, dt, substeps):
            return compiled(t0, tuple(x), tuple(u), get(params), dt, substeps)
    else:
        get = operator.attrgetter(*names)

        def fn(t0, x, u, params, dt, substeps):
            return compiled(t0, tuple(x), tuple(u), *get(params), dt, substeps)
    return fn


def _jit_for(f, n, m, flags=()):
    key = (f, n, m) + tuple(flags)
    try:
        return _JIT[key]
    except KeyError:
        pass
    fn = None
    if jit_enabled():
        try:
            names, src = _jit_source(f, n, m, flags)
            compiled = _jit_load(src)
            fn = _jit_wrapper(compiled, names)
            _JIT_COMPILED[key] = compiled, names
        except (ValueError, OSError):
            fn = None
    _JIT[key] = fn
    return fn
