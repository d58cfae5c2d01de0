"""Scalar expression graphs: trace a computation, differentiate it, and emit it as code.

Owns the small computer-algebra core shared by the dynamics (``sim.dynamics``) and the model
compiler (``host_tools``): a hash-consed DAG of scalar operations (``add, sub, mul, neg, sin,
cos``) over named variables and constants, with constant folding, exact symbolic
differentiation (forward mode, reverse mode), and emission as straight-line Python source
(a list-returning function, an array-writing kernel for numba, or a batch form over numpy arrays).
It knows nothing about robots.

Why a DAG and not numpy: the same traced expression of the Lagrangian yields the observer
terms for any serial chain (their gradients), a fast plant, and the program the FPGA executes.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

__all__ = ["Graph", "Node"]

_COMMUTATIVE = {"add", "mul"}


class Node:
    """One scalar value in a :class:`Graph` (an operation on earlier nodes, a variable or a constant)."""

    __slots__ = ("graph", "op", "args", "value", "index", "name")

    def __init__(self, graph: "Graph", op: str, args: tuple, value: float | None, index: int, name: str | None):
        self.graph, self.op, self.args, self.value, self.index, self.name = graph, op, args, value, index, name

    # arithmetic with nodes and Python numbers
    def _lift(self, other) -> "Node":
        return other if isinstance(other, Node) else self.graph.const(float(other))

    def __add__(self, other):
        return self.graph.add(self, self._lift(other))

    __radd__ = __add__

    def __sub__(self, other):
        return self.graph.sub(self, self._lift(other))

    def __rsub__(self, other):
        return self.graph.sub(self._lift(other), self)

    def __mul__(self, other):
        return self.graph.mul(self, self._lift(other))

    __rmul__ = __mul__

    def __neg__(self):
        return self.graph.neg(self)

    @property
    def is_const(self) -> bool:
        return self.op == "const"

    def __repr__(self) -> str:
        if self.op == "const":
            return f"{self.value!r}"
        if self.op == "var":
            return self.name
        return f"t{self.index}"


class Graph:
    """A hash-consed DAG: building the same operation twice returns the same node (CSE for free)."""

    def __init__(self):
        self.nodes: list[Node] = []
        self._memo: dict = {}
        self.variables: dict[str, Node] = {}
        self.zero = self.const(0.0)
        self.one = self.const(1.0)

    # ----------------------------------------------------------------- construction
    def _make(self, op: str, args: tuple = (), value: float | None = None, name: str | None = None) -> Node:
        if op in _COMMUTATIVE and args[0].index > args[1].index:
            args = (args[1], args[0])
        key = (op, value if op == "const" else name, tuple(a.index for a in args))
        node = self._memo.get(key)
        if node is None:
            node = Node(self, op, args, value, len(self.nodes), name)
            self.nodes.append(node)
            self._memo[key] = node
        return node

    def const(self, value: float) -> Node:
        value = float(value)
        if value == 0.0:
            value = 0.0          # fold -0.0 into 0.0
        return self._make("const", value=value)

    def var(self, name: str) -> Node:
        if name in self.variables:
            return self.variables[name]
        node = self._make("var", name=name)
        self.variables[name] = node
        return node

    def add(self, a: Node, b: Node) -> Node:
        if a.is_const and b.is_const:
            return self.const(a.value + b.value)
        if a.is_const and a.value == 0.0:
            return b
        if b.is_const and b.value == 0.0:
            return a
        if b.op == "neg":
            return self.sub(a, b.args[0])
        if a.op == "neg":
            return self.sub(b, a.args[0])
        return self._make("add", (a, b))

    def sub(self, a: Node, b: Node) -> Node:
        if a.is_const and b.is_const:
            return self.const(a.value - b.value)
        if b.is_const and b.value == 0.0:
            return a
        if a.is_const and a.value == 0.0:
            return self.neg(b)
        if a is b:
            return self.zero
        if b.op == "neg":
            return self.add(a, b.args[0])
        return self._make("sub", (a, b))

    def mul(self, a: Node, b: Node) -> Node:
        if a.is_const and b.is_const:
            return self.const(a.value * b.value)
        if b.is_const:
            a, b = b, a
        if a.is_const:
            if a.value == 0.0:
                return self.zero
            if a.value == 1.0:
                return b
            if a.value == -1.0:
                return self.neg(b)
        if a.op == "neg" and b.op == "neg":
            return self.mul(a.args[0], b.args[0])
        if a.op == "neg":
            return self.neg(self.mul(a.args[0], b))
        if b.op == "neg":
            return self.neg(self.mul(a, b.args[0]))
        return self._make("mul", (a, b))

    def neg(self, a: Node) -> Node:
        if a.is_const:
            return self.const(-a.value)
        if a.op == "neg":
            return a.args[0]
        return self._make("neg", (a,))

    def sin(self, a: Node) -> Node:
        if a.is_const:
            return self.const(math.sin(a.value))
        return self._make("sin", (a,))

    def cos(self, a: Node) -> Node:
        if a.is_const:
            return self.const(math.cos(a.value))
        return self._make("cos", (a,))

    def sum(self, items: Iterable) -> Node:
        total = self.zero
        for item in items:
            total = total + item
        return total

    # ----------------------------------------------------------------- analysis
    def ancestors(self, outputs: Sequence[Node]) -> list[Node]:
        """The nodes the outputs depend on, in topological (index) order."""
        seen = set()
        stack = [n for n in outputs]
        while stack:
            node = stack.pop()
            if node.index in seen:
                continue
            seen.add(node.index)
            stack.extend(node.args)
        return [self.nodes[i] for i in sorted(seen)]

    def count_ops(self, outputs: Sequence[Node]) -> dict[str, int]:
        counts: dict[str, int] = {}
        for node in self.ancestors(outputs):
            counts[node.op] = counts.get(node.op, 0) + 1
        return counts

    # ----------------------------------------------------------------- differentiation
    def jvp(self, outputs: Sequence[Node], tangents: dict[Node, Node]) -> list[Node]:
        """Directional derivatives: d outputs along ``tangents`` ({variable: tangent node}).

        With ``tangents = {x: one}`` this is the partial derivative by ``x``.
        """
        deriv: dict[int, Node] = {}
        for node in self.ancestors(outputs):
            op = node.op
            if op == "const":
                d = self.zero
            elif op == "var":
                d = tangents.get(node, self.zero)
            elif op == "add":
                d = deriv[node.args[0].index] + deriv[node.args[1].index]
            elif op == "sub":
                d = deriv[node.args[0].index] - deriv[node.args[1].index]
            elif op == "mul":
                a, b = node.args
                d = deriv[a.index] * b + a * deriv[b.index]
            elif op == "neg":
                d = -deriv[node.args[0].index]
            elif op == "sin":
                d = self.cos(node.args[0]) * deriv[node.args[0].index]
            elif op == "cos":
                d = -(self.sin(node.args[0]) * deriv[node.args[0].index])
            else:  # pragma: no cover - the op set is closed
                raise ValueError(f"cannot differentiate op {op!r}")
            deriv[node.index] = d
        return [deriv[o.index] for o in outputs]

    def grad(self, output: Node, wrt: Sequence[Node]) -> list[Node]:
        """Reverse-mode gradient of one scalar by the variables ``wrt`` (one sweep for all)."""
        order = self.ancestors([output])
        adjoint: dict[int, Node] = {output.index: self.one}
        for node in reversed(order):
            a = adjoint.get(node.index)
            if a is None or (a.is_const and a.value == 0.0):
                continue
            op = node.op
            if op in ("const", "var"):
                continue
            args = node.args
            if op == "add":
                contrib = ((args[0], a), (args[1], a))
            elif op == "sub":
                contrib = ((args[0], a), (args[1], -a))
            elif op == "mul":
                contrib = ((args[0], a * args[1]), (args[1], a * args[0]))
            elif op == "neg":
                contrib = ((args[0], -a),)
            elif op == "sin":
                contrib = ((args[0], a * self.cos(args[0])),)
            elif op == "cos":
                contrib = ((args[0], -(a * self.sin(args[0]))),)
            else:  # pragma: no cover
                raise ValueError(f"cannot differentiate op {op!r}")
            for arg, value in contrib:
                prev = adjoint.get(arg.index)
                adjoint[arg.index] = value if prev is None else prev + value
        return [adjoint.get(v.index, self.zero) for v in wrt]

    # ----------------------------------------------------------------- evaluation
    def evaluate(self, outputs: Sequence[Node], values: dict[str, float]) -> list[float]:
        """Evaluate with Python floats (slow path, for checks)."""
        result: dict[int, float] = {}
        for node in self.ancestors(outputs):
            op, args = node.op, node.args
            if op == "const":
                v = node.value
            elif op == "var":
                v = values[node.name]
            elif op == "add":
                v = result[args[0].index] + result[args[1].index]
            elif op == "sub":
                v = result[args[0].index] - result[args[1].index]
            elif op == "mul":
                v = result[args[0].index] * result[args[1].index]
            elif op == "neg":
                v = -result[args[0].index]
            elif op == "sin":
                v = math.sin(result[args[0].index])
            else:
                v = math.cos(result[args[0].index])
            result[node.index] = v
        return [result[o.index] for o in outputs]

    #: Code layouts :meth:`source` emits.  ``list``: ``f(in0, ...) -> list`` (one float per
    #: output).  ``array``: ``f(in0, ..., out)`` writes ``out[k]`` for 1-D input and output arrays,
    #: the form numba compiles (``sim.kernels``).  ``batch``: the same code with every input and
    #: output indexed ``[:, j]``, so one call evaluates a whole batch ``(B, n) -> (B, m)`` with
    #: numpy (or with numba, over the same arrays).
    LAYOUTS = ("list", "array", "batch")

    def source(self, outputs: Sequence[Node], inputs: Sequence[Sequence[str]], name: str = "traced",
               layout: str = "list") -> str:
        """Straight-line Python source of ``outputs`` as a function of input vectors.

        ``inputs`` is a list of variable-name lists; the function takes one sequence per list
        (e.g. ``f(q, qd)``).  Every layout (:data:`LAYOUTS`) performs the same floating-point
        operations in the same order, so they agree to the last bit (sin and cos come from
        ``math`` for the scalar layouts and from ``numpy`` for ``batch``, both the C library's).
        The code needs ``_sin`` and ``_cos`` in its namespace.
        """
        if layout not in self.LAYOUTS:
            raise ValueError(f"layout {layout!r}; expected one of {self.LAYOUTS}")
        column = "[:, {}]" if layout == "batch" else "[{}]"
        args = [f"_in{k}" for k in range(len(inputs))] + (["_out"] if layout != "list" else [])
        lines = [f"def {name}({', '.join(args)}):"]
        where: dict[str, str] = {}
        for k, names in enumerate(inputs):
            for j, vname in enumerate(names):
                where[vname] = f"_in{k}" + column.format(j)
        symbol: dict[int, str] = {}
        for node in self.ancestors(outputs):
            op, args_ = node.op, node.args
            if op == "const":
                symbol[node.index] = repr(node.value)
                continue
            if op == "var":
                if node.name not in where:
                    raise ValueError(f"variable {node.name!r} is not among the inputs")
                symbol[node.index] = where[node.name]
                continue
            s = [symbol[a.index] for a in args_]
            if op == "add":
                expr = f"{s[0]} + {s[1]}"
            elif op == "sub":
                expr = f"{s[0]} - {s[1]}"
            elif op == "mul":
                expr = f"{s[0]} * {s[1]}"
            elif op == "neg":
                expr = f"-{s[0]}"
            elif op == "sin":
                expr = f"_sin({s[0]})"
            else:
                expr = f"_cos({s[0]})"
            lines.append(f"    t{node.index} = {expr}")
            symbol[node.index] = f"t{node.index}"
        if layout == "list":
            lines.append(f"    return [{', '.join(symbol[o.index] for o in outputs)}]")
        else:
            for k, o in enumerate(outputs):
                lines.append(f"    _out{column.format(k)} = {symbol[o.index]}")
        return "\n".join(lines) + "\n"

    def compile(self, outputs: Sequence[Node], inputs: Sequence[Sequence[str]], name: str = "traced"):
        """Straight-line Python for ``outputs`` as a function of input vectors.

        ``inputs`` is a list of variable-name lists; the function takes one sequence per list
        (e.g. ``f(q, qd)``) and returns a flat list of floats, one per output (:meth:`source`,
        layout ``list``).
        """
        namespace = {"_sin": math.sin, "_cos": math.cos}
        code = self.source(outputs, inputs, name, "list")
        exec(compile(code, f"<{name}>", "exec"), namespace)  # noqa: S102 - our own generated code
        return namespace[name]
