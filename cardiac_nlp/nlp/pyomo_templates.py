"""Expression-template compiler: Pyomo expressions -> batched CasADi kernels.

Rule-generated models (finite elements, discretised PDEs, data misfits) consist of a huge number of
scalar expressions that share a handful of *structures*.  This module exploits that:

1. :class:`TermCompiler` walks one Pyomo expression (O(nodes), one Python call per node) and emits a
   postfix **program**: a tuple of tokens in which every non-fixed variable is replaced by its local
   *slot* number (first-appearance order) and every numeric leaf -- literal constants, mutable
   ``Param`` values, fixed ``Var`` values, sub-expressions without variables -- by the parameter
   token :data:`PARAM`.  The program is the expression's **template key**: ``x[i]**2 + 3.1*y[i]`` and
   ``x[j]**2 + 0.7*y[j]`` both compile to ``(0, '^:2', 'c', 1, '*', 'sum:2')`` with parameters
   ``[3.1]`` and ``[0.7]``.  Integer-valued literal exponents are kept in the key (``'^:2'``) so that
   CasADi sees ``sq(x)`` rather than ``pow(x, p)``, whose derivative is NaN at ``x = 0`` for ``p = 1``.
2. :func:`split_sum` first cuts every constraint body and the objective into summands (distributing
   constant factors and negations over sums), then :class:`TemplateCollector` groups the compiled
   terms by key (a dict lookup per term).  Each :class:`TemplateGroup` stores, per member, the row the
   term contributes to, the global indices of its variables and its parameter values.
3. :class:`TemplateKernels` interprets a program once into a CasADi SX graph and builds three small
   functions of ``(x_local, p[, w])``: the value, the structurally non-zero entries of the local
   gradient, and the lower-triangular non-zeros of ``w * Hessian``.
4. :class:`CompiledRows` evaluates a vector of rows r(x) (each row a sum of terms) for all members of
   all templates at once: one ``Function.map(N)`` call per template through CasADi's zero-copy buffer
   interface, then one ``numpy.bincount`` scatter into rows / Jacobian non-zeros / Hessian entries with
   index maps computed at build time.  Templates that are linear in x are evaluated once at build time
   and become one constant sparse block.

Fixed variables, mutable parameters and variable-free sub-expressions are *parameters*: their Pyomo
objects are remembered, and :meth:`CompiledRows.refresh_parameters` re-reads them without recompiling.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Sequence

import casadi
import numpy as np
from pyomo.core.expr import numeric_expr as nx
from pyomo.core.expr import relational_expr as rx
from pyomo.core.expr.numvalue import native_numeric_types, value as pyomo_value

from cardiac_nlp.errors import InputError
from cardiac_nlp.fem import native

#: Token of a numeric leaf (literal, Param, fixed Var, variable-free sub-expression) in a program.
PARAM = "c"

_UNARY_FUNCTIONS: dict[str, Callable] = {
    "exp": casadi.exp, "log": casadi.log, "log10": casadi.log10, "sqrt": casadi.sqrt,
    "sin": casadi.sin, "cos": casadi.cos, "tan": casadi.tan,
    "asin": casadi.asin, "acos": casadi.acos, "atan": casadi.atan,
    "sinh": casadi.sinh, "cosh": casadi.cosh, "tanh": casadi.tanh,
    "asinh": casadi.asinh, "acosh": casadi.acosh, "atanh": casadi.atanh,
    "abs": casadi.fabs, "ceil": casadi.ceil, "floor": casadi.floor,
}

_BINARY_OPERATORS: dict[str, Callable] = {
    "*": lambda a, b: a * b,
    "/": lambda a, b: a / b,
    "^": lambda a, b: a ** b,
    "<=": casadi.le,
    "<": casadi.lt,
    "==": casadi.eq,
}


class _TokenTable:
    """Interned tokens with an arity or exponent suffix (``'sum:3'``, ``'^:2'``), built once each."""

    def __init__(self, prefix: str):
        self._prefix = prefix
        self._tokens: dict[int, str] = {}

    def __getitem__(self, number: int) -> str:
        token = self._tokens.get(number)
        if token is None:
            token = self._tokens[number] = f"{self._prefix}:{number}"
        return token


_SUM = _TokenTable("sum")
_MAX = _TokenTable("max")
_MIN = _TokenTable("min")
_INTEGER_POWER = _TokenTable("^")


def scatter_add(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """``out[index[k]] += values[k]`` into a new float array of ``size`` (``numpy.bincount``)."""
    if index.size == 0:
        return np.zeros(size)
    return np.bincount(index, weights=values, minlength=size)


def scatter_into(out: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:
    """``out[index[k]] += values[k]`` in place, without a temporary of ``out``'s size (the compiled loop of
    :func:`cardiac_nlp.fem.native.scatter_add`, else ``numpy.add.at``)."""
    if index.size == 0:
        return
    if not native.scatter_add(out, index, values):
        np.add.at(out, index, values)


# --------------------------------------------------------------------------------------------------
# Variable numbering
# --------------------------------------------------------------------------------------------------
class VariableIndex:
    """Numbers the non-fixed Pyomo variables in order of first appearance (the NLP's columns)."""

    def __init__(self):
        self.variables: list = []
        self.column_of: dict[int, int] = {}  # id(var) -> column

    def column(self, var) -> int:
        """Column of ``var``, assigning the next free one on first sight."""
        key = id(var)
        column = self.column_of.get(key)
        if column is None:
            column = self.column_of[key] = len(self.variables)
            self.variables.append(var)
        return column

    def __len__(self) -> int:
        return len(self.variables)


# --------------------------------------------------------------------------------------------------
# Expression walking
# --------------------------------------------------------------------------------------------------
class CompiledTerm(NamedTuple):
    """One expression compiled to a template (a named tuple: cheap to create per term).

    ``key`` is the postfix program, ``columns`` the global variable column of each local slot,
    ``params`` the value of each :data:`PARAM` leaf in program order and ``sources`` the pairs
    ``(parameter position, Pyomo object)`` whose value must be re-read on refresh.
    """

    key: tuple
    columns: list[int]
    params: list[float]
    sources: list[tuple[int, object]]


class _HandlerTable(dict):
    """node class -> handler; an unknown class is classified (by ``classify(node)``) on first use."""

    def __init__(self, classify: Callable):
        super().__init__()
        self._classify = classify

    def __missing__(self, cls: type) -> Callable:
        def classify_then_handle(node) -> None:
            handler = self[cls] = self._classify(node)
            handler(node)
        return classify_then_handle


class TermCompiler:
    """Compiles Pyomo expressions into :class:`CompiledTerm` s (see the module docstring).

    Handlers are looked up by the node's class in a dict filled lazily, so the walk costs one dict
    lookup and two Python calls per node (~0.5 us).  Supported: sums (incl. linear expressions), products,
    monomials, division, powers, negation, the unary functions of :data:`_UNARY_FUNCTIONS`,
    ``abs``, ``Expr_if`` with (ranged) inequality / equality conditions, n-ary max/min, named
    Expressions (inlined), Params and fixed Vars (as parameters).  External functions are refused.
    """

    def __init__(self, variable_index: VariableIndex):
        self._variable_index = variable_index
        self._column_of = variable_index.column_of
        self._program: list = []
        self._slot_of: dict[int, int] = {}
        self._columns: list[int] = []
        self._params: list = []
        self._sources: list[tuple[int, object]] = []
        self._handlers = _HandlerTable(self._handler_for)

    # -- public ------------------------------------------------------------------------------------
    def compile(self, expr, factors: tuple = ()) -> CompiledTerm:
        """Compile ``expr`` (times/divided by the fixed-valued ``factors`` of :func:`split_sum`).

        The compiler's scratch state is reset afterwards.
        """
        try:
            self._walk(expr)
            for operator, factor in factors:
                self._walk(factor)
                self._program.append(operator)
            return CompiledTerm(tuple(self._program), self._columns, self._params, self._sources)
        finally:
            self._program = []
            self._slot_of = {}
            self._columns = []
            self._params = []
            self._sources = []

    # -- walk ----------------------------------------------------------------------------------------
    def _walk(self, node) -> None:
        self._handlers[node.__class__](node)

    def _handler_for(self, node) -> Callable:
        """Choose the handler of a node class (called once per class)."""
        cls = node.__class__
        if cls in native_numeric_types:
            return self._on_literal
        if not hasattr(node, "is_expression_type"):
            raise InputError(f"cannot compile a {cls.__name__} inside a Pyomo expression",
                             field="expression", fix="use Pyomo components and numbers only")
        if node.is_expression_type():
            if node.is_named_expression_type():
                return self._on_named_expression
            if isinstance(node, (nx.ExternalFunctionExpression, nx.NPV_ExternalFunctionExpression)):
                raise InputError("external functions are not supported by the Pyomo bridge",
                                 field=str(node), fix="write the function as a Pyomo expression")
            if isinstance(node, rx.RelationalExpression):
                return self._relational_handler(node)
            if not node.is_potentially_variable():
                return self._on_fixed_value
            return self._numeric_handler(node)
        if node.is_variable_type():
            return self._on_variable
        if not node.is_potentially_variable():
            return self._on_fixed_value
        raise InputError(f"unsupported Pyomo node {cls.__name__}", field=str(node),
                         fix="express it with sums, products, powers and unary functions")

    def _numeric_handler(self, node) -> Callable:
        if isinstance(node, nx.SumExpression):
            return self._on_sum
        if isinstance(node, nx.DivisionExpression):
            return self._binary_handler("/")
        if isinstance(node, nx.ProductExpression):  # includes MonomialTermExpression
            return self._binary_handler("*")
        if isinstance(node, nx.PowExpression):
            return self._on_power
        if isinstance(node, nx.NegationExpression):
            return self._on_negation
        if isinstance(node, nx.AbsExpression):
            return self._unary_handler("abs")
        if isinstance(node, nx.UnaryFunctionExpression):
            return self._on_unary_function
        if isinstance(node, nx.Expr_ifExpression):
            return self._on_expr_if
        if isinstance(node, nx.MaxExpression):
            return self._nary_handler(_MAX)
        if isinstance(node, nx.MinExpression):
            return self._nary_handler(_MIN)
        raise InputError(f"unsupported Pyomo expression {node.__class__.__name__}", field=str(node),
                         fix="express it with sums, products, powers and unary functions")

    def _relational_handler(self, node) -> Callable:
        if isinstance(node, rx.RangedExpression):
            return self._on_ranged
        if isinstance(node, rx.InequalityExpression):
            return self._on_inequality
        if isinstance(node, rx.EqualityExpression):
            return self._binary_handler("==")
        raise InputError(f"unsupported relational expression {node.__class__.__name__}",
                         field=str(node), fix="use <=, <, >=, > or == in Expr_if conditions")

    # -- leaves ------------------------------------------------------------------------------------
    def _on_literal(self, node) -> None:
        self._program.append(PARAM)
        self._params.append(node)

    def _on_fixed_value(self, node) -> None:
        """A Param, a fixed-valued expression or a constant object: a refreshable parameter."""
        self._program.append(PARAM)
        self._sources.append((len(self._params), node))
        self._params.append(_numeric_value(node))

    def _on_variable(self, var) -> None:
        if var.fixed:
            self._on_fixed_value(var)
            return
        key = id(var)
        slot = self._slot_of.get(key)
        if slot is None:
            slot = self._slot_of[key] = len(self._columns)
            column = self._column_of.get(key)
            if column is None:
                column = self._variable_index.column(var)
            self._columns.append(column)
        self._program.append(slot)

    # -- operators ---------------------------------------------------------------------------------
    # Children are dispatched inline (``handlers[child.__class__](child)``) rather than through
    # :meth:`_walk`: one Python call per node instead of two.
    def _on_named_expression(self, node) -> None:
        expr = node.expr
        self._handlers[expr.__class__](expr)

    def _on_sum(self, node) -> None:
        args = node.args
        handlers = self._handlers
        for arg in args:
            handlers[arg.__class__](arg)
        self._program.append(_SUM[len(args)])

    def _binary_handler(self, token: str) -> Callable:
        handlers = self._handlers

        def on_binary(node) -> None:
            left, right = node.args
            handlers[left.__class__](left)
            handlers[right.__class__](right)
            self._program.append(token)
        return on_binary

    def _unary_handler(self, token: str) -> Callable:
        handlers = self._handlers

        def on_unary(node) -> None:
            arg = node.args[0]
            handlers[arg.__class__](arg)
            self._program.append(token)
        return on_unary

    def _nary_handler(self, table: _TokenTable) -> Callable:
        def on_nary(node) -> None:
            args = node.args
            for arg in args:
                self._walk(arg)
            self._program.append(table[len(args)])
        return on_nary

    def _on_unary_function(self, node) -> None:
        """exp, log, sin, ...: one Pyomo class for all of them, the name is per node."""
        name = node.getname()
        if name not in _UNARY_FUNCTIONS:
            raise InputError(f"unsupported unary function '{name}'", field=str(node),
                             fix=f"use one of {sorted(_UNARY_FUNCTIONS)}")
        self._walk(node.args[0])
        self._program.append(name)

    def _on_power(self, node) -> None:
        base, exponent = node.args
        self._walk(base)
        if exponent.__class__ in native_numeric_types and float(exponent).is_integer():
            self._program.append(_INTEGER_POWER[int(exponent)])
        else:
            self._walk(exponent)
            self._program.append("^")

    def _on_negation(self, node) -> None:
        self._walk(node.args[0])
        self._program.append("neg")

    def _on_expr_if(self, node) -> None:
        for arg in node.args:
            self._walk(arg)
        self._program.append("if")

    def _on_inequality(self, node) -> None:
        left, right = node.args
        self._walk(left)
        self._walk(right)
        self._program.append("<" if node.strict else "<=")

    def _on_ranged(self, node) -> None:
        for arg in node.args:
            self._walk(arg)
        lower_strict, upper_strict = node.strict
        self._program.append(f"range:{int(bool(lower_strict))}{int(bool(upper_strict))}")


def _numeric_value(node) -> float:
    """Current float value of a fixed-valued Pyomo object, with a clear error when it has none."""
    try:
        result = pyomo_value(node)
    except ValueError as err:  # uninitialised Param / fixed Var without a value
        raise InputError(f"no value: {err}", field=str(node),
                         fix="give every Param and fixed Var a value before building the NLP") from err
    if result is None:
        raise InputError("fixed value is None", field=str(node),
                         fix="give every fixed Var a value before building the NLP")
    return float(result)


def _refreshed_value(node) -> float:
    """Like :func:`_numeric_value`, refusing a variable that was unfixed since compilation."""
    if node.is_variable_type() and not node.fixed:
        raise InputError(f"variable {node.name} was unfixed after the NLP was built",
                         fix="build a new NLP after fixing or unfixing variables")
    return _numeric_value(node)


def split_sum(expr) -> list[tuple[object, tuple]]:
    """Split ``expr`` into summands ``(term, factors)`` with ``expr == sum(term * factors)``.

    Nested sums and named expressions are flattened, and negations, products with a fixed-valued
    factor (number, Param, variable-free expression) and divisions by one are distributed over the
    sums below them, so that ``h**2 * sum_i (u_i - d_i)**2`` yields one small term per ``i``.
    ``factors`` is a tuple of ``(operator, value)`` with operator ``'*'`` or ``'/'``.
    """
    terms: list[tuple[object, tuple]] = []
    pending: list[tuple[object, tuple]] = [(expr, ())]
    while pending:
        node, factors = pending.pop()
        kind = _SPLIT_KIND.get(node.__class__)
        if kind is None:
            kind = _SPLIT_KIND[node.__class__] = _split_kind(node)
        if kind is _LEAF:
            terms.append((node, factors))
        elif kind is _SUM_NODE:
            pending.extend((arg, factors) for arg in reversed(node.args))
        elif kind is _NAMED:
            pending.append((node.expr, factors))
        elif kind is _NEGATION:
            pending.append((node.args[0], factors + (("*", -1),)))
        else:
            numerator, denominator = node.args
            if kind is _DIVISION and _is_fixed_valued(denominator):
                pending.append((numerator, factors + (("/", denominator),)))
            elif kind is _PRODUCT and _is_fixed_valued(numerator) and not _is_fixed_valued(denominator):
                pending.append((denominator, factors + (("*", numerator),)))
            elif kind is _PRODUCT and _is_fixed_valued(denominator) and not _is_fixed_valued(numerator):
                pending.append((numerator, factors + (("*", denominator),)))
            else:
                terms.append((node, factors))
    return terms


_LEAF, _SUM_NODE, _NAMED, _NEGATION, _DIVISION, _PRODUCT = (
    "leaf", "sum", "named", "negation", "division", "product")
_SPLIT_KIND: dict[type, str] = {}


def _split_kind(node) -> str:
    """How :func:`split_sum` treats a node class (decided once per class)."""
    if node.__class__ in native_numeric_types or not hasattr(node, "is_expression_type"):
        return _LEAF
    if not node.is_expression_type():
        return _LEAF
    if node.is_named_expression_type():
        return _NAMED
    if not node.is_potentially_variable():
        return _LEAF
    if isinstance(node, nx.SumExpression):
        return _SUM_NODE
    if isinstance(node, nx.NegationExpression):
        return _NEGATION
    if isinstance(node, nx.DivisionExpression):
        return _DIVISION
    if isinstance(node, nx.ProductExpression):
        return _PRODUCT
    return _LEAF


def _is_fixed_valued(node) -> bool:
    """A number or a Pyomo object that cannot contain a variable (Param, NPV expression)."""
    return node.__class__ in native_numeric_types or not node.is_potentially_variable()


# --------------------------------------------------------------------------------------------------
# Grouping
# --------------------------------------------------------------------------------------------------
@dataclass
class TemplateGroup:
    """All terms sharing one template key, in insertion order (flat member-major lists)."""

    key: tuple
    n_vars: int
    n_params: int
    rows: list[int] = field(default_factory=list)
    columns: list[int] = field(default_factory=list)
    params: list[float] = field(default_factory=list)
    sources: list[tuple[int, object]] = field(default_factory=list)

    @property
    def size(self) -> int:
        return len(self.rows)


class TemplateCollector:
    """Compiles terms ``(row, expression)`` and groups them by template key.

    With ``ungrouped=True`` every expression is its own template and is not split into summands: the
    reference mode used to check that grouping and scattering change nothing.
    """

    def __init__(self, variable_index: VariableIndex, *, ungrouped: bool = False):
        self.compiler = TermCompiler(variable_index)
        self.ungrouped = ungrouped
        self.groups: dict[tuple, TemplateGroup] = {}
        self.n_terms = 0
        self.n_tokens = 0  # program tokens emitted, ~ expression nodes walked

    def add_row(self, row: int, expr) -> None:
        """Add ``expr`` as (a sum of terms contributing to) row ``row``."""
        terms = [(expr, ())] if self.ungrouped else split_sum(expr)
        for term, factors in terms:
            self.add_term(row, term, factors)

    def add_term(self, row: int, expr, factors: tuple = ()) -> None:
        """Add one term ``expr * factors`` (see :func:`split_sum`) to row ``row``."""
        compiled = self.compiler.compile(expr, factors)
        key = (self.n_terms,) + compiled.key if self.ungrouped else compiled.key
        self.n_terms += 1
        self.n_tokens += len(compiled.key)
        group = self.groups.get(key)
        if group is None:
            group = self.groups[key] = TemplateGroup(compiled.key, len(compiled.columns),
                                                     len(compiled.params))
        offset = len(group.params)
        group.rows.append(row)
        group.columns.extend(compiled.columns)
        group.params.extend(compiled.params)
        if compiled.sources:
            group.sources.extend((offset + position, obj) for position, obj in compiled.sources)


# --------------------------------------------------------------------------------------------------
# CasADi kernels
# --------------------------------------------------------------------------------------------------
def build_casadi_expression(program: Sequence, x: casadi.SX, p: casadi.SX) -> casadi.SX:
    """Interpret a postfix program on CasADi symbols (``x``: local variables, ``p``: parameters)."""
    stack: list = []
    next_param = 0
    for token in program:
        if token.__class__ is int:
            stack.append(x[token])
        elif token == PARAM:
            stack.append(p[next_param])
            next_param += 1
        elif token in _BINARY_OPERATORS:
            right = stack.pop()
            stack.append(_BINARY_OPERATORS[token](stack.pop(), right))
        elif token in _UNARY_FUNCTIONS:
            stack.append(_UNARY_FUNCTIONS[token](stack.pop()))
        elif token == "neg":
            stack.append(-stack.pop())
        elif token == "if":
            else_value = stack.pop()
            then_value = stack.pop()
            stack.append(casadi.if_else(stack.pop(), then_value, else_value))
        elif token.startswith("range:"):
            upper = stack.pop()
            body = stack.pop()
            lower = stack.pop()
            lower_op = casadi.lt if token[6] == "1" else casadi.le
            upper_op = casadi.lt if token[7] == "1" else casadi.le
            stack.append(casadi.logic_and(lower_op(lower, body), upper_op(body, upper)))
        else:
            name, _, number = token.partition(":")
            count = int(number)
            if name == "^":
                stack.append(stack.pop() ** count)
                continue
            args = stack[-count:]
            del stack[-count:]
            if name == "sum":
                result = args[0]
                for arg in args[1:]:
                    result = result + arg
            elif name in ("max", "min"):
                combine = casadi.fmax if name == "max" else casadi.fmin
                result = args[0]
                for arg in args[1:]:
                    result = combine(result, arg)
            else:  # pragma: no cover - the compiler emits no other token
                raise ValueError(f"unknown program token {token!r}")
            stack.append(result)
    if len(stack) != 1 or next_param != p.numel():
        raise ValueError("malformed template program")  # pragma: no cover - compiler invariant
    return stack[0]


class TemplateKernels:
    """The CasADi functions of one template (built once per template key).

    * ``value(x_local, p) -> scalar``
    * ``gradient(x_local, p) -> nz`` -- structurally non-zero gradient entries, local columns in
      :attr:`gradient_slots`
    * ``hessian(x_local, p, w) -> nz`` -- lower-triangular entries of ``w * d2/dx2``, local
      (row, column) pairs in :attr:`hessian_slots`
    """

    def __init__(self, program: tuple, n_vars: int, n_params: int):
        x = casadi.SX.sym("x", n_vars)
        p = casadi.SX.sym("p", n_params)
        w = casadi.SX.sym("w")
        expr = build_casadi_expression(program, x, p)
        gradient = casadi.jacobian(expr, x)
        self.is_linear = not casadi.depends_on(gradient, x)
        self.gradient_slots = np.asarray(gradient.sparsity().get_col(), dtype=np.int64)
        self.value = casadi.Function("value", [x, p], [expr])
        self.gradient = casadi.Function("gradient", [x, p], [gradient.nz[:]])
        if self.is_linear:
            self.hessian_slots = np.zeros((0, 2), dtype=np.int64)
            self.hessian = None
        else:
            lower = casadi.tril(casadi.hessian(expr, x)[0])
            rows, cols = lower.sparsity().get_triplet()
            self.hessian_slots = np.column_stack([rows, cols]).astype(np.int64).reshape(-1, 2)
            self.hessian = casadi.Function("hessian", [x, p, w], [w * lower.nz[:]])


#: CasADi options compiling a mapped kernel to machine code with the system C compiler.
JIT_OPTIONS = {"jit": True, "compiler": "shell", "jit_options": {"compiler": "gcc", "flags": ["-O2"]}}
_jit_names = itertools.count()


def jit_compiled(function: casadi.Function) -> casadi.Function:
    """``function`` wrapped and compiled by CasADi's JIT (gcc), loop of a ``map`` included.

    Compiling the *mapped* function (not the per-member kernel) is what pays: the loop over the
    members then runs in C, ~30x faster than CasADi's virtual machine on small kernels, for ~0.3 s of
    compilation per kernel.
    """
    symbols = [casadi.MX.sym(f"in{k}", function.sparsity_in(k)) for k in range(function.n_in())]
    name = f"{function.name()}_jit{next(_jit_names)}"
    try:
        return casadi.Function(name, symbols, function.call(symbols), JIT_OPTIONS)
    except RuntimeError as err:
        raise InputError(f"CasADi JIT compilation failed: {err}", field="jit",
                         fix="install gcc or build the NLP with jit=False") from err


class _MappedCall:
    """``function.map(n)`` bound to numpy arrays through CasADi's zero-copy buffer interface.

    The arrays are kept referenced; callers refill the inputs in place and call :meth:`__call__`.
    With ``jit`` the mapped function is compiled to machine code first (:func:`jit_compiled`).
    """

    def __init__(self, function: casadi.Function, n: int, inputs: Sequence[np.ndarray],
                 outputs: Sequence[np.ndarray], jit: bool = False):
        self._arrays = (list(inputs), list(outputs))
        mapped = function.map(n)
        if jit:
            mapped = jit_compiled(mapped)
        self._buffer, self._evaluate = mapped.buffer()
        for i, array in enumerate(inputs):
            self._buffer.set_arg(i, memoryview(_contiguous(array)))
        for i, array in enumerate(outputs):
            self._buffer.set_res(i, memoryview(_contiguous(array)))

    def __call__(self) -> None:
        self._evaluate()


def _contiguous(array: np.ndarray) -> np.ndarray:
    if not array.flags.c_contiguous or array.dtype != np.float64:
        raise ValueError("CasADi buffers need C-contiguous float64 arrays")  # pragma: no cover
    return array


class BatchedTemplate:
    """All members of one non-linear template, evaluated together.

    Inputs are gathered with ``numpy.take`` into preallocated (members x slots) arrays; outputs land in
    views of the owning :class:`CompiledRows`' entry arrays (member-major, matching CasADi's
    column-major layout of ``map`` outputs).
    """

    def __init__(self, kernels: TemplateKernels, group: TemplateGroup, params: np.ndarray,
                 value_out: np.ndarray, gradient_out: np.ndarray, jit: bool = False):
        n = group.size
        self.jit = jit
        self.kernels = kernels
        self.rows = np.asarray(group.rows, dtype=np.int64)
        self.columns = np.asarray(group.columns, dtype=np.int64).reshape(n, group.n_vars)
        self.params = params
        self.x_local = np.zeros((n, group.n_vars))
        self.weights = np.zeros(n)
        self._value = _MappedCall(kernels.value, n, [self.x_local, params], [value_out], jit)
        self._gradient = _MappedCall(kernels.gradient, n, [self.x_local, params],
                                     [gradient_out.reshape(n, -1)], jit)
        self._hessian: _MappedCall | None = None

    def gradient_entries(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, column) of every gradient entry, in output order."""
        slots = self.kernels.gradient_slots
        return np.repeat(self.rows, slots.size), self.columns[:, slots].ravel()

    def hessian_entries(self) -> tuple[np.ndarray, np.ndarray]:
        """Global (row >= column) of every Hessian entry, in output order."""
        slots = self.kernels.hessian_slots
        first = self.columns[:, slots[:, 0]].ravel()
        second = self.columns[:, slots[:, 1]].ravel()
        return np.maximum(first, second), np.minimum(first, second)

    def bind_hessian(self, hessian_out: np.ndarray) -> None:
        n = self.rows.size
        self._hessian = _MappedCall(self.kernels.hessian, n, [self.x_local, self.params, self.weights],
                                    [hessian_out.reshape(n, -1)], self.jit)

    def gather(self, x: np.ndarray) -> None:
        np.take(x, self.columns, out=self.x_local)

    def evaluate_values(self) -> None:
        self._value()

    def evaluate_gradients(self) -> None:
        self._gradient()

    def evaluate_hessians(self, row_weights: np.ndarray) -> None:
        np.take(row_weights, self.rows, out=self.weights)
        self._hessian()


class _LinearTemplate:
    """A template that is linear in x: evaluated at x = 0 only, whenever parameters change."""

    def __init__(self, kernels: TemplateKernels, group: TemplateGroup, params: np.ndarray):
        self.kernels = kernels
        self.rows = np.asarray(group.rows, dtype=np.int64)
        self.columns = np.asarray(group.columns, dtype=np.int64).reshape(group.size, group.n_vars)
        self.params = params


@dataclass
class _LinearBlock:
    """Linear and constant terms: rows = A x + b, with A's triplets (duplicates allowed)."""

    rows: np.ndarray
    cols: np.ndarray
    coefficients: np.ndarray
    constant: np.ndarray  # (n_rows,)


class CompiledRows:
    """A vector of rows r(x), each a sum of templated terms, with batched derivatives.

    Parameters
    ----------
    collector:
        the compiled and grouped terms.
    n_rows, n_vars:
        dimensions of r and x.
    kernel_cache:
        maps template keys to :class:`TemplateKernels`, shared between row sets built from one model.
    jit:
        compile the mapped kernels of the non-linear templates to machine code (:func:`jit_compiled`).

    After construction the Jacobian sparsity is fixed: :attr:`jacobian_rows`/:attr:`jacobian_cols`
    (unique, sorted by row then column).  :meth:`hessian_entry_structure` gives the (duplicated)
    lower-triangular Hessian entries that :meth:`hessian_entries` fills; the caller merges them.
    """

    def __init__(self, collector: TemplateCollector, n_rows: int, n_vars: int,
                 kernel_cache: dict[tuple, TemplateKernels] | None = None, *, jit: bool = False):
        self.n_rows = n_rows
        self.n_vars = n_vars
        cache = {} if kernel_cache is None else kernel_cache
        groups = list(collector.groups.values())
        kernels = []
        for group in groups:
            kernel = cache.get(group.key)
            if kernel is None:
                kernel = cache[group.key] = TemplateKernels(group.key, group.n_vars, group.n_params)
            kernels.append(kernel)
        self.n_templates = len(groups)
        self.n_terms = sum(g.size for g in groups)
        self.n_tokens = collector.n_tokens

        # parameters (and the Pyomo objects to refresh them from)
        self._params = [np.asarray(g.params, dtype=np.float64).reshape(g.size, g.n_params)
                        for g in groups]
        self._sources = []
        for group, params in zip(groups, self._params):
            positions = np.fromiter((pos for pos, _ in group.sources), dtype=np.int64,
                                    count=len(group.sources))
            self._sources.append((params.reshape(-1), positions, [obj for _, obj in group.sources]))

        linear = [i for i, k in enumerate(kernels) if k.is_linear]
        nonlinear = [i for i, k in enumerate(kernels) if not k.is_linear]
        self._linear_templates = [_LinearTemplate(kernels[i], groups[i], self._params[i]) for i in linear]
        self._linear = self._evaluate_linear_block()

        # non-linear templates write into segments of these entry arrays
        value_sizes = [groups[i].size for i in nonlinear]
        gradient_sizes = [groups[i].size * kernels[i].gradient_slots.size for i in nonlinear]
        self._term_values = np.zeros(sum(value_sizes))
        self._gradient_values = np.zeros(sum(gradient_sizes))
        self._templates: list[BatchedTemplate] = []
        value_at = gradient_at = 0
        for i, value_size, gradient_size in zip(nonlinear, value_sizes, gradient_sizes):
            self._templates.append(BatchedTemplate(
                kernels[i], groups[i], self._params[i],
                self._term_values[value_at:value_at + value_size],
                self._gradient_values[gradient_at:gradient_at + gradient_size], jit))
            value_at += value_size
            gradient_at += gradient_size
        self._term_rows = (np.concatenate([t.rows for t in self._templates])
                           if self._templates else np.zeros(0, dtype=np.int64))

        # Jacobian sparsity: union of the linear block and all template gradients
        nl_entries = [t.gradient_entries() for t in self._templates]
        nl_rows = np.concatenate([r for r, _ in nl_entries]) if nl_entries else np.zeros(0, np.int64)
        nl_cols = np.concatenate([c for _, c in nl_entries]) if nl_entries else np.zeros(0, np.int64)
        keys = np.concatenate([self._linear.rows * n_vars + self._linear.cols,
                               nl_rows * n_vars + nl_cols])
        unique_keys, position = np.unique(keys, return_inverse=True)
        self.jacobian_rows = unique_keys // max(n_vars, 1)
        self.jacobian_cols = unique_keys % max(n_vars, 1)
        self._linear_to_jacobian = position[:self._linear.rows.size]
        self._gradient_to_jacobian = position[self._linear.rows.size:]
        self._linear_jacobian = scatter_add(self._linear_to_jacobian, self._linear.coefficients,
                                            unique_keys.size)
        self._hessian_values: np.ndarray | None = None

    # -- structure ---------------------------------------------------------------------------------
    @property
    def jacobian_nnz(self) -> int:
        return int(self.jacobian_rows.size)

    @property
    def template_sizes(self) -> list[int]:
        """Members per template (linear ones included), for diagnostics."""
        return [t.rows.size for t in self._linear_templates] + [t.rows.size for t in self._templates]

    def hessian_entry_structure(self) -> tuple[np.ndarray, np.ndarray]:
        """Global (row >= col) of every entry :meth:`hessian_entries` returns (with duplicates).

        The first call also binds the Hessian kernels to their output buffers.
        """
        entries = [t.hessian_entries() for t in self._templates]
        sizes = [r.size for r, _ in entries]
        self._hessian_values = np.zeros(sum(sizes))
        at = 0
        for template, size in zip(self._templates, sizes):
            if size:
                template.bind_hessian(self._hessian_values[at:at + size])
            at += size
        if not entries:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return (np.concatenate([r for r, _ in entries]), np.concatenate([c for _, c in entries]))

    # -- evaluation --------------------------------------------------------------------------------
    def values(self, x: np.ndarray) -> np.ndarray:
        """r(x), shape (n_rows,)."""
        linear = self._linear
        result = linear.constant + scatter_add(linear.rows, linear.coefficients * x[linear.cols],
                                               self.n_rows)
        if self._templates:
            for template in self._templates:
                template.gather(x)
                template.evaluate_values()
            result += scatter_add(self._term_rows, self._term_values, self.n_rows)
        return result

    def jacobian_values(self, x: np.ndarray) -> np.ndarray:
        """Non-zeros of dr/dx in the order of (:attr:`jacobian_rows`, :attr:`jacobian_cols`)."""
        if not self._templates:
            return self._linear_jacobian.copy()
        for template in self._templates:
            template.gather(x)
            template.evaluate_gradients()
        return self._linear_jacobian + scatter_add(self._gradient_to_jacobian, self._gradient_values,
                                                   self.jacobian_nnz)

    def hessian_entries(self, x: np.ndarray, row_weights: np.ndarray) -> np.ndarray:
        """Entries of sum_i w_i d2r_i/dx2 in the order of :meth:`hessian_entry_structure`.

        The returned array is an internal buffer, overwritten by the next call.
        """
        if self._hessian_values is None:
            raise RuntimeError("call hessian_entry_structure() before hessian_entries()")
        for template in self._templates:
            if template.kernels.hessian_slots.size:
                template.gather(x)
                template.evaluate_hessians(row_weights)
        return self._hessian_values

    # -- parameters --------------------------------------------------------------------------------
    def refresh_parameters(self) -> None:
        """Re-read fixed Var / mutable Param values and recompute the constant linear block."""
        for flat_params, positions, objects in self._sources:
            if objects:
                flat_params[positions] = [_refreshed_value(obj) for obj in objects]
        self._linear = self._evaluate_linear_block()
        self._linear_jacobian = scatter_add(self._linear_to_jacobian, self._linear.coefficients,
                                            self.jacobian_nnz)

    def _evaluate_linear_block(self) -> _LinearBlock:
        """Coefficients (gradient at x=0) and constants (value at x=0) of the linear templates."""
        rows, cols, coefficients = [], [], []
        constant = np.zeros(self.n_rows)
        for template in self._linear_templates:
            n, n_vars = template.columns.shape
            at_zero = np.zeros((n, n_vars))
            values = np.zeros(n)
            _MappedCall(template.kernels.value, n, [at_zero, template.params], [values])()
            constant += scatter_add(template.rows, values, self.n_rows)
            slots = template.kernels.gradient_slots
            if slots.size:
                gradient = np.zeros((n, slots.size))
                _MappedCall(template.kernels.gradient, n, [at_zero, template.params], [gradient])()
                rows.append(np.repeat(template.rows, slots.size))
                cols.append(template.columns[:, slots].ravel())
                coefficients.append(gradient.ravel())
        if not rows:
            empty = np.zeros(0, dtype=np.int64)
            return _LinearBlock(empty, empty, np.zeros(0), constant)
        return _LinearBlock(np.concatenate(rows), np.concatenate(cols),
                            np.concatenate(coefficients), constant)


__all__ = [
    "PARAM", "scatter_add", "scatter_into", "VariableIndex", "CompiledTerm", "TermCompiler", "split_sum",
    "TemplateGroup", "TemplateCollector", "build_casadi_expression", "TemplateKernels", "JIT_OPTIONS", "jit_compiled",
    "BatchedTemplate", "CompiledRows",
]
