"""A CasADi point function cut into small Pyomo expression trees with auxiliary variables.

Converting a constitutive law straight into Pyomo would give expressions of thousands of nodes per
quadrature point (the CasADi graph of P(F, p, m) shares sub-expressions, Pyomo expressions are trees).
:class:`LiftedPointLaw` walks the graph's instruction list once and cuts it into small trees, introducing an
``aux`` variable for every shared sub-expression larger than ``share_threshold`` nodes (and for any tree
larger than ``max_tree``).  For the isochoric HO law this gives 9 aux variables and about 550 expression
nodes per point (instead of ~17,000), the same few templates at every point of every state, so the bridge's
template compiler (:mod:`cardiac_nlp.nlp.pyomo_templates`) evaluates them with one ``Function.map`` per
template.  The CasADi graph of ``ConstitutiveModel.symbols()`` stays the single source of truth of the law.

:func:`lifted_stress_law` lifts ``(F, p, [fib], free fields) -> (P_total, J - 1)`` of a
:class:`~cardiac_nlp.materials.constitutive.ConstitutiveModel`, with constant fibres and fixed fields
folded into the graph.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import casadi as ca
import numpy as np
import pyomo.environ as pyo

from ..errors import InputError
from ..materials.constitutive import ConstitutiveModel

_BINARY_OPS = {ca.OP_ADD: "add", ca.OP_SUB: "sub", ca.OP_MUL: "mul", ca.OP_DIV: "div", ca.OP_POW: "pow",
               ca.OP_CONSTPOW: "pow", ca.OP_LT: "lt", ca.OP_LE: "le", ca.OP_EQ: "eq",
               ca.OP_IF_ELSE_ZERO: "ifz", ca.OP_FMAX: "fmax", ca.OP_FMIN: "fmin"}
_UNARY_OPS = {ca.OP_NEG: "neg", ca.OP_SQ: "sq", ca.OP_TWICE: "twice", ca.OP_EXP: "exp",
              ca.OP_EXPM1: "expm1", ca.OP_LOG: "log", ca.OP_SQRT: "sqrt", ca.OP_INV: "inv",
              ca.OP_FABS: "fabs", ca.OP_TANH: "tanh", ca.OP_ASSIGN: "id"}
_BOOLEAN = frozenset({"lt", "le", "eq"})


class _NumpyOps:
    """Vectorised evaluation of lifted trees (arrays over points)."""

    add = staticmethod(np.add)
    sub = staticmethod(np.subtract)
    mul = staticmethod(np.multiply)
    div = staticmethod(np.divide)
    pow = staticmethod(np.power)
    lt = staticmethod(np.less)
    le = staticmethod(np.less_equal)
    eq = staticmethod(np.equal)
    fmax = staticmethod(np.maximum)
    fmin = staticmethod(np.minimum)
    neg = staticmethod(np.negative)
    exp = staticmethod(np.exp)
    expm1 = staticmethod(np.expm1)
    log = staticmethod(np.log)
    sqrt = staticmethod(np.sqrt)
    fabs = staticmethod(np.abs)
    tanh = staticmethod(np.tanh)

    @staticmethod
    def ifz(cond, value):
        return np.where(cond, value, 0.0)

    @staticmethod
    def sq(x):
        return x * x

    @staticmethod
    def twice(x):
        return 2.0 * x

    @staticmethod
    def inv(x):
        return 1.0 / x

    @staticmethod
    def id(x):
        return x


def _is_number(x) -> bool:
    return isinstance(x, (float, int, np.floating, np.integer))


class _PyomoOps:
    """Pyomo expressions (Python floats fold: numeric sub-trees stay numbers)."""

    add = staticmethod(lambda a, b: a + b)
    sub = staticmethod(lambda a, b: a - b)
    mul = staticmethod(lambda a, b: a * b)
    div = staticmethod(lambda a, b: a / b)
    neg = staticmethod(lambda a: -a)
    exp = staticmethod(pyo.exp)
    log = staticmethod(pyo.log)
    sqrt = staticmethod(pyo.sqrt)
    tanh = staticmethod(pyo.tanh)

    @staticmethod
    def pow(a, b):
        if _is_number(b) and float(b).is_integer() and not _is_number(a):
            return a ** int(b)
        return a ** b

    @staticmethod
    def expm1(a):
        return math.expm1(a) if _is_number(a) else pyo.exp(a) - 1.0

    @staticmethod
    def fabs(a):
        return abs(a)

    @staticmethod
    def lt(a, b):
        return a < b

    @staticmethod
    def le(a, b):
        return a <= b

    @staticmethod
    def eq(a, b):
        return a == b  # numbers: a bool; Pyomo: an equality expression (Expr_if condition)

    @staticmethod
    def ifz(cond, value):
        if isinstance(cond, (bool, np.bool_)):
            return value if cond else 0.0
        return pyo.Expr_if(IF=cond, THEN=value, ELSE=0.0)

    @staticmethod
    def fmax(a, b):
        if _is_number(a) and _is_number(b):
            return max(a, b)
        return pyo.Expr_if(IF=a >= b, THEN=a, ELSE=b)

    @staticmethod
    def fmin(a, b):
        if _is_number(a) and _is_number(b):
            return min(a, b)
        return pyo.Expr_if(IF=a <= b, THEN=a, ELSE=b)

    @staticmethod
    def sq(x):
        return x * x if _is_number(x) else x ** 2

    @staticmethod
    def twice(x):
        return 2.0 * x

    @staticmethod
    def inv(x):
        return 1.0 / x

    @staticmethod
    def id(x):
        return x


_INFIX = {"add": "+", "sub": "-", "mul": "*", "div": "/"}


def _source(tree) -> str:
    """Python source of a lifted tree: leaves are locals ``<input>_<nz>``, aux ``A[j]``, functions ``ops.*``.

    +, -, *, / are Python operators (valid for floats, numpy arrays and Pyomo expressions alike), so
    numeric sub-trees fold to numbers when the leaves are numbers.
    """
    head = tree[0]
    if head == "in":
        return f"{tree[1]}_{tree[2]}"
    if head == "c":
        return f"({tree[1]!r})"
    if head == "aux":
        return f"A[{tree[1]}]"
    args = [_source(arg) for arg in tree[1:]]
    if head in _INFIX:
        return f"({args[0]}{_INFIX[head]}{args[1]})"
    if head == "neg":
        return f"(-{args[0]})"
    if head == "twice":
        return f"(2.0*{args[0]})"
    if head == "inv":
        return f"(1.0/{args[0]})"
    if head == "id":
        return args[0]
    return f"ops.{head}({', '.join(args)})"


def _leaves(tree, found: set) -> set:
    if tree[0] == "in":
        found.add((tree[1], tree[2]))
    elif tree[0] not in ("c", "aux"):
        for arg in tree[1:]:
            _leaves(arg, found)
    return found


def _compile_function(name: str, header: str, body: list[str]) -> Callable:
    source = f"def {name}({header}):\n" + "\n".join("    " + line for line in body) + "\n"
    namespace: dict[str, Any] = {}
    exec(compile(source, f"<lifted {name}>", "exec"), namespace)  # noqa: S102 - generated from CasADi ops
    return namespace[name]


class LiftedPointLaw:
    """A CasADi point function cut into small expression trees with auxiliary variables.

    Parameters
    ----------
    function:
        CasADi SX ``Function`` (point-wise, e.g. ``(F9, p, m) -> (P9, Jm1)``).
    input_names:
        a name per function input (``leaf(name, nz)`` receives them).
    share_threshold:
        a sub-expression used more than once becomes an aux variable if its tree has more nodes.
    max_tree:
        any tree with more nodes becomes an aux variable.
    constant_inputs:
        inputs that are numbers at every point (e.g. per-point fibres): sub-expressions of them alone
        fold to numbers when emitted, so they count as one node and are never lifted.

    Attributes: ``aux_trees`` (definition of aux j, may use aux < j), ``output_trees`` (one per output
    non-zero, outputs concatenated), ``output_sizes``, ``nodes_per_point`` (sum of tree sizes: what the
    Pyomo walk costs per point), ``n_aux``.
    """

    def __init__(self, function: ca.Function, input_names: Sequence[str], *, share_threshold: int = 8,
                 max_tree: int = 60, constant_inputs: Sequence[str] = ()):
        if function.n_in() != len(input_names):
            raise ValueError("one name per function input")
        # every instruction its own work element: node identity = work index
        fn = function.expand() if not function.is_a("SXFunction") else function
        fn = ca.Function(fn.name() + "_lifted", fn.sx_in(), fn.call(fn.sx_in()), {"live_variables": False})
        self.input_names = tuple(input_names)
        self.input_sizes = tuple(fn.nnz_in(k) for k in range(fn.n_in()))
        self.output_sizes = tuple(fn.nnz_out(k) for k in range(fn.n_out()))
        self.share_threshold = share_threshold
        self.max_tree = max_tree
        n = fn.n_instructions()
        uses: dict[int, int] = {}
        for k in range(n):
            if fn.instruction_id(k) in (ca.OP_INPUT, ca.OP_CONST):
                continue
            for w in fn.instruction_input(k):
                uses[w] = uses.get(w, 0) + 1
        node: dict[int, tuple] = {}
        size: dict[int, int] = {}
        constant: dict[int, bool] = {}  # depends on constants and constant inputs only
        constant_names = set(constant_inputs)
        self.aux_trees: list[tuple] = []
        outputs: dict[tuple[int, int], tuple] = {}
        for k in range(n):
            op = fn.instruction_id(k)
            out = fn.instruction_output(k)
            inp = fn.instruction_input(k)
            if op == ca.OP_INPUT:
                node[out[0]], size[out[0]] = ("in", self.input_names[inp[0]], int(inp[1])), 1
                constant[out[0]] = self.input_names[inp[0]] in constant_names
                continue
            if op == ca.OP_CONST:
                node[out[0]], size[out[0]] = ("c", float(fn.instruction_constant(k))), 1
                constant[out[0]] = True
                continue
            if op == ca.OP_OUTPUT:
                outputs[(out[0], out[1])] = node[inp[0]]
                continue
            if op in _BINARY_OPS:
                name = _BINARY_OPS[op]
                args = (node[inp[0]], node[inp[1]])
                s = 1 + size[inp[0]] + size[inp[1]]
            elif op in _UNARY_OPS:
                name = _UNARY_OPS[op]
                args = (node[inp[0]],)
                s = 1 + size[inp[0]]
            else:
                raise InputError(f"CasADi operation {op} is not supported by the Pyomo lifting",
                                 field="constitutive law", fix="use arithmetic, exp/log/sqrt, if_else")
            tree = (name,) + args
            w = out[0]
            constant[w] = all(constant[i] for i in inp)
            if constant[w]:
                s = 1  # folds to a number
            elif name not in _BOOLEAN and ((uses.get(w, 0) > 1 and s > share_threshold) or s > max_tree):
                self.aux_trees.append(tree)
                tree, s = ("aux", len(self.aux_trees) - 1), 1
            node[w], size[w] = tree, s
        self.output_trees: list[tuple] = []
        for k, nnz in enumerate(self.output_sizes):
            for i in range(nnz):
                self.output_trees.append(outputs.get((k, i), ("c", 0.0)))
        self.n_aux = len(self.aux_trees)
        self.constant_inputs = tuple(constant_inputs)
        self.aux_sizes = [self._folded_size(t) for t in self.aux_trees]
        self.output_tree_sizes = [self._folded_size(t) for t in self.output_trees]
        self.nodes_per_point = int(sum(self.aux_sizes) + sum(self.output_tree_sizes))
        self.function = function

        self._compile()

    def _folded_size(self, tree) -> int:
        """Nodes of a tree once the sub-trees of constants and constant inputs are folded."""
        if tree[0] in ("in", "c", "aux") or self._is_constant(tree):
            return 1
        return 1 + sum(self._folded_size(arg) for arg in tree[1:])

    def _is_constant(self, tree) -> bool:
        if tree[0] == "c":
            return True
        if tree[0] == "in":
            return tree[1] in self.constant_inputs
        if tree[0] == "aux":
            return False
        return all(self._is_constant(arg) for arg in tree[1:])

    def _compile(self) -> None:
        """Generate two Python functions from the trees (once per law).

        * ``sequential(L, ops) -> (A, outputs)``: aux values computed in order and substituted (numpy
          evaluation, or Pyomo expressions with every aux inlined);
        * ``lifted(L, A, ops) -> (aux definitions, outputs)`` in terms of given aux objects (the Pyomo
          variables of one point).
        ``L`` maps an input name to the list (or array columns) of its non-zeros.
        """
        leaves: set = set()
        for tree in self.aux_trees + self.output_trees:
            _leaves(tree, leaves)
        bind = [f"{n}_{i} = L[{n!r}][{i}]" for n, i in sorted(leaves)]
        outputs = "[" + ", ".join(_source(t) for t in self.output_trees) + "]"
        sequential = bind + [f"A = [None] * {self.n_aux}"]
        sequential += [f"A[{j}] = {_source(t)}" for j, t in enumerate(self.aux_trees)]
        sequential += [f"return A, {outputs}"]
        self._sequential = _compile_function("sequential", "L, ops", sequential)
        definitions = "[" + ", ".join(_source(t) for t in self.aux_trees) + "]"
        self._lifted = _compile_function("lifted", "L, A, ops", bind + [f"return {definitions}, {outputs}"])

    # -- evaluation ----------------------------------------------------------------------------------
    def evaluate(self, inputs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(aux (n, n_aux), outputs (n, n_outputs)) at n points; ``inputs[name]`` is (n, size)."""
        arrays = {k: np.asarray(v, float) for k, v in inputs.items()}
        n = next(iter(arrays.values())).shape[0]
        columns = {k: [v[:, i] for i in range(v.shape[1])] for k, v in arrays.items()}
        with np.errstate(all="ignore"):
            aux, out = self._sequential(columns, _NumpyOps)
        ones = np.ones(n)
        aux = np.column_stack([a * ones for a in aux]) if self.n_aux else np.zeros((n, 0))
        return aux, np.column_stack([o * ones for o in out])

    def point_expressions(self, leaves: Mapping[str, Sequence], aux_vars: Sequence) -> tuple[list, list]:
        """Pyomo expressions (aux definitions, outputs) at one point, in terms of its aux variables."""
        return self._lifted(leaves, aux_vars, _PyomoOps)

    def inlined_outputs(self, leaves: Mapping[str, Sequence]) -> list:
        """Outputs with every aux substituted (closed expressions, e.g. the homogeneous model)."""
        return self._sequential(leaves, _PyomoOps)[1]

    def summary(self) -> dict:
        return {"n_aux": self.n_aux, "nodes_per_point": self.nodes_per_point,
                "max_tree": int(max(self.aux_sizes + self.output_tree_sizes)),
                "graph_instructions": int(self.function.n_instructions())}


def lifted_stress_law(model: ConstitutiveModel, *, fibres: np.ndarray | None = None,
                      fixed_fields: Mapping[str, float] | None = None, share_threshold: int = 8,
                      max_tree: int = 60) -> tuple[LiftedPointLaw, tuple[str, ...]]:
    """Lift ``(F, p, [fib], free fields) -> (P_total (9, row-major), J - 1)`` of a constitutive model.

    ``fibres``: constant (3, 3) rows f, s, n substituted into the graph (e.g. the shear cube's axes), or
    ``None`` to keep them as a per-point input named ``"fib"``.  ``fixed_fields``: field values folded into
    the graph (e.g. the LV material parameters when only gamma is free).  Returns the law and the names of
    the free fields, in the order of the ``"m"`` input.
    """
    s = model.symbols()
    fixed = dict(fixed_fields or {})
    names = model.field_names
    free = tuple(n for n in names if n not in fixed)
    m_free = ca.SX.sym("m", len(free))
    m_full = ca.vertcat(*[m_free[free.index(n)] if n in free else ca.SX(float(fixed[n])) for n in names])
    P = ca.substitute([s["P"], s["Jm1"]], [s["m"]], [m_full])
    ins = [s["F"], s["p"]]
    labels = ["F", "p"]
    if fibres is not None:
        fib = ca.DM(np.asarray(fibres, float).reshape(9).tolist())
        P = ca.substitute(P, [s["fib"]], [fib])
    else:
        ins.append(s["fib"])
        labels.append("fib")
    ins.append(m_free)
    labels.append("m")
    fn = ca.Function(f"P_{model.key}".replace("-", "_"), ins, [ca.densify(P[0]), ca.densify(P[1])])
    law = LiftedPointLaw(fn, labels, share_threshold=share_threshold, max_tree=max_tree,
                         constant_inputs=("fib",) if fibres is None else ())
    return law, free


__all__ = ["LiftedPointLaw", "lifted_stress_law"]
