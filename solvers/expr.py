"""Safe expressions for user-written model strings (ODE right-hand sides, outputs, costs, references).

The language is a subset of Python's expression syntax. Text is parsed with :func:`ast.parse` and
translated, through a whitelist, into a small immutable tree of our own (:class:`Node`); it is never
evaluated by Python. The tree is then built into CasADi (:func:`to_casadi`) or evaluated with numpy
(:func:`to_numpy`), and it can be inspected (:func:`names_in`, :func:`functions_in`).

Allowed
    finite numbers (``2``, ``0.4``, ``1e-3``), the constants ``pi`` and ``e``, declared names (a
    declared name shadows a constant of the same name); ``+ - * / **`` and unary ``-`` ``+``;
    comparisons ``< <= > >= == !=`` (value 1 or 0; ``a < b < c`` means ``a < b and b < c``);
    ``and``, ``or``, ``not`` (value 1 or 0; any nonzero value counts as true); the functions of
    :data:`FUNCTIONS` (``abs``, ``min``, ``max`` are aliases of ``fabs``, ``fmin``, ``fmax``),
    among them ``if_else(cond, a, b)``.
Refused
    everything else, with a message naming the text and the reason: attributes, subscripts,
    strings, ``True``/``False`` (write 1 or 0), ``None``, complex numbers, ``//`` and ``%``
    (write ``floor(a / b)`` or ``fmod(a, b)``), ``^`` (write ``**``), bit operators, ``x if c else
    y`` (write ``if_else(c, x, y)``), keyword or starred arguments, lambdas, comprehensions,
    assignments, several statements.
Limits
    :data:`MAX_LENGTH` characters, :data:`MAX_NODES` nodes, :data:`MAX_DEPTH` levels of nesting
    (each operator of a chain ``a + b + c`` is one level), a constant exponent at most
    :data:`MAX_EXPONENT` in magnitude, and every constant part (a sub-expression without names,
    such as ``1/0`` or ``1e300**2``) must evaluate to a finite number.
"""

from __future__ import annotations

import ast
import difflib
import functools
import math
import operator
import sys
import threading
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NoReturn

import casadi
import numpy as np

from .errors import ProblemError

__all__ = [
    "ALIASES",
    "CONSTANTS",
    "FUNCTIONS",
    "MAX_DEPTH",
    "MAX_EXPONENT",
    "MAX_LENGTH",
    "MAX_NODES",
    "Binary",
    "Call",
    "Compare",
    "Logic",
    "Name",
    "Node",
    "Num",
    "Unary",
    "functions_in",
    "names_in",
    "parse",
    "parse_many",
    "to_casadi",
    "to_numpy",
    "to_text",
]

MAX_LENGTH = 10_000
MAX_NODES = 5_000
MAX_DEPTH = 100
MAX_EXPONENT = 64.0

FUNCTIONS: dict[str, int | tuple[int, int]] = {
    "sin": 1,
    "cos": 1,
    "tan": 1,
    "asin": 1,
    "acos": 1,
    "atan": 1,
    "sinh": 1,
    "cosh": 1,
    "tanh": 1,
    "asinh": 1,
    "acosh": 1,
    "atanh": 1,
    "exp": 1,
    "expm1": 1,
    "log": 1,
    "log1p": 1,
    "log10": 1,
    "sqrt": 1,
    "fabs": 1,
    "sign": 1,
    "floor": 1,
    "ceil": 1,
    "atan2": 2,
    "hypot": 2,
    "fmod": 2,
    "fmin": 2,
    "fmax": 2,
    "if_else": 3,
}
"""Canonical function name -> number of arguments (or ``(min, max)``)."""

ALIASES = {"abs": "fabs", "min": "fmin", "max": "fmax"}
"""Accepted spellings -> canonical function name (the tree holds the canonical name)."""

CONSTANTS = {"pi": math.pi, "e": math.e}
"""Named constants; they become :class:`Num` nodes that remember their name."""

_INV_LN10 = 1.0 / math.log(10.0)


# --------------------------------------------------------------------------------------------
# The tree


class Node:
    """Base of the expression tree (immutable; ``str(node)`` is :func:`to_text`)."""

    __slots__ = ()

    def __str__(self) -> str:
        return to_text(self)


@dataclass(frozen=True, slots=True)
class Num(Node):
    """A finite number; ``name`` is set for a named constant (``pi``), which prints by name."""

    value: float
    name: str | None = None

    def __post_init__(self) -> None:
        # one zero: -0.0 would make atan2 and 1/x depend on a sign CasADi does not keep
        if self.value == 0:
            object.__setattr__(self, "value", 0.0)


@dataclass(frozen=True, slots=True)
class Name(Node):
    """A declared symbol (state, input, parameter, ``t``, ...)."""

    id: str


@dataclass(frozen=True, slots=True)
class Unary(Node):
    """``-a``, ``+a`` or ``not a`` (``op`` is ``"-"``, ``"+"`` or ``"not"``)."""

    op: str
    arg: Node


@dataclass(frozen=True, slots=True)
class Binary(Node):
    """Arithmetic ``left op right`` with ``op`` one of ``+ - * / **``."""

    op: str
    left: Node
    right: Node


@dataclass(frozen=True, slots=True)
class Compare(Node):
    """``left op right`` with ``op`` one of ``< <= > >= == !=``; the value is 1 or 0."""

    op: str
    left: Node
    right: Node


@dataclass(frozen=True, slots=True)
class Logic(Node):
    """``args[0] op args[1] op ...`` with ``op`` ``"and"`` or ``"or"``; the value is 1 or 0."""

    op: str
    args: tuple[Node, ...]


@dataclass(frozen=True, slots=True)
class Call(Node):
    """A call of a function of :data:`FUNCTIONS` (``func`` is the canonical name)."""

    func: str
    args: tuple[Node, ...]


# --------------------------------------------------------------------------------------------
# Operators shared by the numpy evaluation and the constant check of the parser

_BINOPS: dict[type[ast.operator], str] = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_REFUSED_BINOPS: dict[type[ast.operator], str] = {
    ast.BitXor: "'^' is not allowed: use ** for powers ('^' is bitwise xor in Python syntax)",
    ast.FloorDiv: "'//' is not allowed: write floor(a / b)",
    ast.Mod: "'%' is not allowed: write fmod(a, b)",
    ast.MatMult: "'@' (matrix multiplication) is not allowed",
    ast.BitAnd: "'&' (bitwise and) is not allowed: write 'and'",
    ast.BitOr: "'|' (bitwise or) is not allowed: write 'or'",
    ast.LShift: "'<<' (bit shift) is not allowed",
    ast.RShift: "'>>' (bit shift) is not allowed",
}
_CMPOPS: dict[type[ast.cmpop], str] = {
    ast.Lt: "<",
    ast.LtE: "<=",
    ast.Gt: ">",
    ast.GtE: ">=",
    ast.Eq: "==",
    ast.NotEq: "!=",
}
_REFUSED_CMPOPS: dict[type[ast.cmpop], str] = {
    ast.Is: "'is' is not allowed: write ==",
    ast.IsNot: "'is not' is not allowed: write !=",
    ast.In: "'in' is not allowed",
    ast.NotIn: "'not in' is not allowed",
}

_NP_BINARY: dict[str, Callable[[Any, Any], Any]] = {
    "+": np.add,
    "-": np.subtract,
    "*": np.multiply,
    "/": np.divide,
    "**": np.power,
}
_NP_COMPARE: dict[str, Callable[[Any, Any], Any]] = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
    "==": np.equal,
    "!=": np.not_equal,
}
_NP_CALLS: dict[str, Callable[..., Any]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "asin": np.arcsin,
    "acos": np.arccos,
    "atan": np.arctan,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "asinh": np.arcsinh,
    "acosh": np.arccosh,
    "atanh": np.arctanh,
    "exp": np.exp,
    "expm1": np.expm1,
    "log": np.log,
    "log1p": np.log1p,
    # CasADi builds log10 of a symbol as log(x) * (1/ln 10); both backends use that form so that
    # they agree to the last bit where the logarithms do.
    "log10": lambda a: np.log(a) * _INV_LN10,
    "sqrt": np.sqrt,
    "fabs": np.fabs,
    "sign": np.sign,
    "floor": np.floor,
    "ceil": np.ceil,
    "atan2": np.arctan2,
    "hypot": np.hypot,
    "fmod": np.fmod,
    "fmin": np.fmin,
    "fmax": np.fmax,
    "if_else": lambda c, a, b: np.where(c != 0, a, b),
}

_CASADI_COMPARE: dict[str, Callable[[Any, Any], Any]] = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
    "==": operator.eq,
    "!=": operator.ne,
}
_CASADI_CALLS: dict[str, Callable[..., Any]] = {
    "sin": casadi.sin,
    "cos": casadi.cos,
    "tan": casadi.tan,
    "asin": casadi.asin,
    "acos": casadi.acos,
    "atan": casadi.atan,
    "sinh": casadi.sinh,
    "cosh": casadi.cosh,
    "tanh": casadi.tanh,
    "asinh": casadi.asinh,
    "acosh": casadi.acosh,
    "atanh": casadi.atanh,
    "exp": casadi.exp,
    "expm1": casadi.expm1,
    "log": casadi.log,
    "log1p": casadi.log1p,
    "log10": lambda a: casadi.log(a) * _INV_LN10,
    "sqrt": casadi.sqrt,
    "fabs": casadi.fabs,
    "sign": casadi.sign,
    "floor": casadi.floor,
    "ceil": casadi.ceil,
    "atan2": casadi.atan2,
    "hypot": casadi.hypot,
    "fmod": casadi.fmod,
    "fmin": casadi.fmin,
    "fmax": casadi.fmax,
    "if_else": casadi.if_else,
}


def _np_unary(op: str, a: Any) -> Any:
    if op == "-":
        return np.negative(a)
    if op == "+":
        return a
    return np.asarray(a == 0, dtype=float)  # "not"


def _np_logic(op: str, args: Sequence[Any]) -> Any:
    truth = [np.asarray(a) != 0 for a in args]
    combine = np.logical_and if op == "and" else np.logical_or
    return np.asarray(functools.reduce(combine, truth), dtype=float)


def _np_call(func: str, args: Sequence[Any]) -> Any:
    return _NP_CALLS[func](*args)


# --------------------------------------------------------------------------------------------
# Parsing


def _quoted_choices(words: Sequence[str]) -> str:
    quoted = [repr(w) for w in words]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def _hint(word: str, candidates: Iterable[str]) -> str:
    """`` (did you mean 'x1'?)`` for the closest candidates (case-insensitive), or ``""``."""
    low = word.lower()
    scored = sorted(
        ((difflib.SequenceMatcher(None, low, c.lower()).ratio(), c) for c in set(candidates)),
        key=lambda sc: (-sc[0], sc[1]),
    )
    best = [c for score, c in scored if score >= 0.5][:3]
    return f" (did you mean {_quoted_choices(best)}?)" if best else ""


def _arity_text(arity: int | tuple[int, int]) -> str:
    if isinstance(arity, tuple):
        return f"{arity[0]} to {arity[1]} arguments"
    return f"{arity} argument" + ("" if arity == 1 else "s")


def _accepts(arity: int | tuple[int, int], n: int) -> bool:
    if isinstance(arity, tuple):
        return arity[0] <= n <= arity[1]
    return n == arity


_TOO_DEEP = f"too deeply nested (more than {MAX_DEPTH} levels of operators, calls or brackets)"


class _Parser:
    """Translates one :mod:`ast` tree into :class:`Node` objects, refusing what is not whitelisted.

    Every conversion returns ``(node, value)`` where ``value`` is the float value of a constant
    part (no names in it) and ``None`` otherwise, so constant exponents and constant parts that
    overflow are found in one pass.
    """

    def __init__(self, text: str, names: frozenset[str], field: str) -> None:
        self.text = text
        self.names = names
        self.field = field
        self.count = 0

    def fail(self, message: str) -> NoReturn:
        raise ProblemError(message, self.field)

    def seg(self, node: ast.AST, limit: int = 60) -> str:
        text = ast.get_source_segment(self.text, node) or ast.unparse(node)
        text = " ".join(text.split())
        return text if len(text) <= limit else text[: limit - 3] + "..."

    def made(self, node: Node, value: float | None, source: ast.AST) -> tuple[Node, float | None]:
        self.count += 1
        if self.count > MAX_NODES:
            self.fail(f"too large (more than {MAX_NODES} nodes)")
        if value is not None and not math.isfinite(value):
            self.fail(f"constant part {self.seg(source)!r} is not a finite number (it evaluates to {value})")
        return node, value

    # -- dispatch -------------------------------------------------------------------------

    def expr(self, node: ast.AST, depth: int) -> tuple[Node, float | None]:
        if depth > MAX_DEPTH:
            self.fail(_TOO_DEEP)
        if isinstance(node, ast.Constant):
            return self.constant(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.UnaryOp):
            return self.unary(node, depth)
        if isinstance(node, ast.BinOp):
            return self.binary(node, depth)
        if isinstance(node, ast.Compare):
            return self.compare(node, depth)
        if isinstance(node, ast.BoolOp):
            return self.boolop(node, depth)
        if isinstance(node, ast.Call):
            return self.call(node, depth)
        self.refuse(node)

    def refuse(self, node: ast.AST) -> NoReturn:
        s = self.seg(node)
        if isinstance(node, ast.Attribute):
            hint = f" (write {node.attr}(...) without a prefix)" if node.attr in FUNCTIONS else ""
            self.fail(f"attribute access is not allowed: {s!r}{hint}")
        if isinstance(node, ast.Subscript | ast.Slice):
            self.fail(f"subscripts are not allowed: {s!r}")
        if isinstance(node, ast.Lambda):
            self.fail(f"lambda is not allowed: {s!r}")
        if isinstance(node, ast.ListComp | ast.SetComp | ast.DictComp | ast.GeneratorExp):
            self.fail(f"comprehensions are not allowed: {s!r}")
        if isinstance(node, ast.JoinedStr | ast.FormattedValue):
            self.fail(f"f-strings are not allowed: {s!r}")
        if isinstance(node, ast.IfExp):
            self.fail(
                f"conditional expressions 'a if c else b' are not allowed: write if_else(c, a, b) instead of {s!r}"
            )
        if isinstance(node, ast.NamedExpr):
            self.fail(f"assignments are not allowed (':='): {s!r}")
        if isinstance(node, ast.Starred):
            self.fail(f"starred expressions are not allowed: {s!r}")
        if isinstance(node, ast.Await):
            self.fail(f"await is not allowed: {s!r}")
        if isinstance(node, ast.Yield | ast.YieldFrom):
            self.fail(f"yield is not allowed: {s!r}")
        kinds = {ast.List: "lists", ast.Tuple: "tuples", ast.Set: "sets", ast.Dict: "dicts"}
        for cls, what in kinds.items():
            if isinstance(node, cls):
                self.fail(f"{what} are not allowed: {s!r}")
        self.fail(f"{type(node).__name__} expressions are not allowed: {s!r}")

    # -- leaves ---------------------------------------------------------------------------

    def constant(self, node: ast.Constant) -> tuple[Node, float | None]:
        v = node.value
        if isinstance(v, bool):
            self.fail(f"boolean constants are not allowed: write {int(v)} instead of {v}")
        if isinstance(v, int):
            if abs(v) > sys.float_info.max:
                self.fail(f"number too large: {self.seg(node)} (the largest is about 1.8e308)")
            x = float(v)
        elif isinstance(v, float):
            if not math.isfinite(v):
                self.fail(f"numbers must be finite: {self.seg(node)} is too large")
            x = v
        elif isinstance(v, complex):
            self.fail(f"complex numbers are not allowed: {self.seg(node)!r}")
        elif isinstance(v, str | bytes):
            self.fail(f"string constants are not allowed: {self.seg(node)}")
        elif v is None:
            self.fail("None is not allowed")
        elif v is Ellipsis:
            self.fail("'...' is not allowed")
        else:  # pragma: no cover - ast has no other constants
            self.fail(f"constant {self.seg(node)!r} is not allowed")
        return self.made(Num(x), x, node)

    def name(self, node: ast.Name) -> tuple[Node, float | None]:
        ident = node.id
        if ident in self.names:
            return self.made(Name(ident), None, node)
        if ident in CONSTANTS:
            value = CONSTANTS[ident]
            return self.made(Num(value, ident), value, node)
        if ident in FUNCTIONS or ident in ALIASES:
            self.fail(f"{ident!r} is a function: call it as {ident}(...)")
        if ident.startswith("__"):
            self.fail(f"names beginning with '__' are not allowed: {ident!r}")
        if ident.lower() in ("inf", "infinity", "nan"):
            self.fail(f"{ident!r} is not allowed: numbers must be finite")
        self.fail(f"unknown name {ident!r}" + _hint(ident, [*self.names, *CONSTANTS]))

    # -- operators ------------------------------------------------------------------------

    def unary(self, node: ast.UnaryOp, depth: int) -> tuple[Node, float | None]:
        if isinstance(node.op, ast.Invert):
            self.fail(f"'~' (bitwise not) is not allowed: write 'not' (in {self.seg(node)!r})")
        op = {ast.USub: "-", ast.UAdd: "+", ast.Not: "not"}[type(node.op)]
        arg, value = self.expr(node.operand, depth + 1)
        if op == "-" and isinstance(arg, Num) and arg.name is None:
            return self.made(Num(-arg.value), -arg.value, node)  # a negative literal is one number
        out = None if value is None else float(_np_unary(op, np.float64(value)))
        return self.made(Unary(op, arg), out, node)

    def binary(self, node: ast.BinOp, depth: int) -> tuple[Node, float | None]:
        kind = type(node.op)
        if kind in _REFUSED_BINOPS:
            self.fail(f"{_REFUSED_BINOPS[kind]} (in {self.seg(node)!r})")
        op = _BINOPS[kind]
        left, lv = self.expr(node.left, depth + 1)
        right, rv = self.expr(node.right, depth + 1)
        if op == "**" and rv is not None and not abs(rv) <= MAX_EXPONENT:
            s = self.seg(node.right)
            shown = s if _is_literal(node.right) else f"{s} (= {_number_text(rv)})"
            self.fail(f"exponent {shown} exceeds {MAX_EXPONENT:g} in magnitude (the limit for a constant exponent)")
        out = None
        if lv is not None and rv is not None:
            with np.errstate(all="ignore"):
                out = float(_NP_BINARY[op](np.float64(lv), np.float64(rv)))
        return self.made(Binary(op, left, right), out, node)

    def compare(self, node: ast.Compare, depth: int) -> tuple[Node, float | None]:
        for o in node.ops:
            if type(o) in _REFUSED_CMPOPS:
                self.fail(f"{_REFUSED_CMPOPS[type(o)]} (in {self.seg(node)!r})")
        chained = len(node.ops) > 1
        inner = depth + 2 if chained else depth + 1
        operands = [self.expr(e, inner) for e in (node.left, *node.comparators)]
        pairs: list[tuple[Node, float | None]] = []
        for i, o in enumerate(node.ops):
            (a, av), (b, bv) = operands[i], operands[i + 1]
            op = _CMPOPS[type(o)]
            value = None if av is None or bv is None else float(_NP_COMPARE[op](av, bv))
            pairs.append(self.made(Compare(op, a, b), value, node))
        if not chained:
            return pairs[0]
        values = [v for _, v in pairs]
        out = None if any(v is None for v in values) else float(all(v != 0 for v in values))
        return self.made(Logic("and", tuple(n for n, _ in pairs)), out, node)

    def boolop(self, node: ast.BoolOp, depth: int) -> tuple[Node, float | None]:
        op = "and" if isinstance(node.op, ast.And) else "or"
        parts = [self.expr(v, depth + 1) for v in node.values]
        values = [v for _, v in parts]
        out = None
        if all(v is not None for v in values):
            out = float(_np_logic(op, [np.float64(v) for v in values]))
        return self.made(Logic(op, tuple(n for n, _ in parts)), out, node)

    def call(self, node: ast.Call, depth: int) -> tuple[Node, float | None]:
        f = node.func
        if isinstance(f, ast.Attribute):
            self.refuse(f)
        if not isinstance(f, ast.Name):
            self.fail(f"calls must name a function: {self.seg(node)!r}")
        written = f.id
        func = ALIASES.get(written, written)
        if func not in FUNCTIONS:
            if written in self.names:
                self.fail(f"calls must name a function: {written!r} is a symbol, not a function")
            if written in CONSTANTS:
                self.fail(f"calls must name a function: {written!r} is a constant, not a function")
            if written.startswith("__"):
                self.fail(f"names beginning with '__' are not allowed: {written!r}")
            self.fail(f"unknown function {written!r}" + _hint(written, [*FUNCTIONS, *ALIASES]))
        if node.keywords:
            self.fail(f"keyword arguments are not allowed: {self.seg(node)!r}")
        if any(isinstance(a, ast.Starred) for a in node.args):
            self.fail(f"starred arguments are not allowed: {self.seg(node)!r}")
        arity = FUNCTIONS[func]
        if not _accepts(arity, len(node.args)):
            self.fail(f"{written} takes {_arity_text(arity)}, got {len(node.args)}")
        parts = [self.expr(a, depth + 1) for a in node.args]
        values = [v for _, v in parts]
        out = None
        if all(v is not None for v in values):
            with np.errstate(all="ignore"):
                out = float(_np_call(func, [np.float64(v) for v in values]))
        return self.made(Call(func, tuple(n for n, _ in parts)), out, node)


def _number_text(value: float) -> str:
    if value.is_integer() and abs(value) < 1e16:
        return str(int(value))
    return repr(value)


def _is_literal(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) or (
        isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant)
    )


#: ast.parse in two threads at once can fail with "SystemError: AST constructor recursion
#: depth mismatch" (seen here on CPython 3.11.7 under `make soak`'s load test; cpython
#: gh-106905 reports it in threaded programs). The server parses in its request threads, so
#: parsing is serialized (a parse takes microseconds).
_AST_LOCK = threading.Lock()


def _ast_parse(text: str, mode: str) -> ast.AST:
    with _AST_LOCK:
        if "\\" in text and ("'" in text or '"' in text):
            # Only string literals with escapes make the tokenizer warn; strings are refused anyway.
            # (catch_warnings is process-global, so it is used only on this rare path.)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return ast.parse(text, mode=mode)
        return ast.parse(text, mode=mode)


def _statement_issue(text: str) -> str | None:
    """Why ``text`` is statements rather than one expression, if it parses as statements."""
    try:
        module = _ast_parse(text, "exec")
    except (SyntaxError, RecursionError, MemoryError, ValueError):
        return None
    assert isinstance(module, ast.Module)
    body = module.body
    if not body:
        return "empty expression"
    if len(body) > 1:
        return (
            f"only one expression is allowed, found {len(body)} statements "
            "(separated by ';' or a line break; wrap an expression that spans lines in parentheses)"
        )
    stmt = body[0]
    s = " ".join((ast.get_source_segment(text, stmt) or "").split())[:60]
    if isinstance(stmt, ast.Assign | ast.AugAssign | ast.AnnAssign):
        return f"assignments are not allowed: {s!r} (write only the expression)"
    if not isinstance(stmt, ast.Expr):
        return f"statements are not allowed: {s!r} (write a single expression)"
    return None


def _syntax_message(err: SyntaxError, text: str) -> str:
    msg = err.msg or "invalid syntax"
    if "too many nested" in msg or "too complex" in msg:
        return _TOO_DEEP
    if "Exceeds the limit" in msg and "digits" in msg:
        return "number too large (the largest is about 1.8e308)"
    line = err.lineno or 1
    lines = text.splitlines() or [""]
    col = err.offset or 0
    if col <= 0:  # the parser gives 0 at the end of the input
        col = len(lines[min(line, len(lines)) - 1]) + 1
    where = f"line {line}, column {col}" if len(lines) > 1 else f"column {col}"
    return f"syntax error at {where}: {msg}"


def parse(text: str, names: Iterable[str], field: str = "") -> Node:
    """Parse one expression into a :class:`Node` tree.

    Parameters
    ----------
    text : str
        The expression; surrounding whitespace is ignored.
    names : iterable of str
        The declared symbols (states, inputs, parameters, ``t``, ...). A declared name shadows a
        constant of the same name (``e``).
    field : str
        The field path reported with an error (``model.ode.x1``).

    Returns
    -------
    Node
        The tree; ``parse(to_text(tree), names) == tree``.

    Raises
    ------
    ProblemError
        One issue ``(field, reason)`` naming the offending text and why it is refused.
    """

    def fail(message: str) -> NoReturn:
        raise ProblemError(message, field)

    if not isinstance(text, str):
        fail(f"an expression must be a string, not {type(text).__name__}")
    if "\x00" in text:
        fail("an expression must not contain NUL characters")
    text = text.strip()
    if not text:
        fail("empty expression")
    if len(text) > MAX_LENGTH:
        fail(f"expression too long ({len(text)} characters, limit {MAX_LENGTH})")
    try:
        tree = _ast_parse(text, "eval")
    except SyntaxError as err:
        fail(_statement_issue(text) or _syntax_message(err, text))
    except (RecursionError, MemoryError):
        fail(_TOO_DEEP)
    except ValueError as err:  # pragma: no cover - NUL bytes are refused above
        fail(f"syntax error: {err}")
    assert isinstance(tree, ast.Expression)
    size = sum(isinstance(n, ast.expr) for n in ast.walk(tree))
    if size > MAX_NODES:
        fail(f"too large ({size} nodes, limit {MAX_NODES})")
    parser = _Parser(text, frozenset(names), field)
    try:
        node, _ = parser.expr(tree.body, 1)
    except RecursionError:
        fail(_TOO_DEEP)
    return node


def parse_many(texts: Mapping[str, str] | Sequence[str], names: Iterable[str], field: str) -> list[Node]:
    """Parse several expressions, reporting every bad one.

    Parameters
    ----------
    texts : mapping of str to str, or sequence of str
        The expressions; a mapping's keys (a sequence's indices) extend the field path.
    names : iterable of str
        The declared symbols, as for :func:`parse`.
    field : str
        The path of the collection; entry ``k`` is reported as ``f"{field}.{k}"``.

    Returns
    -------
    list of Node
        In the order of ``texts``.

    Raises
    ------
    ProblemError
        With one issue per bad entry, each under its own path.
    """
    if isinstance(texts, str):
        raise TypeError("parse_many takes a mapping or a sequence of expressions, not one string")
    declared = frozenset(names)
    items = texts.items() if isinstance(texts, Mapping) else enumerate(texts)
    nodes: list[Node] = []
    issues: list[tuple[str, str]] = []
    for key, text in items:
        path = f"{field}.{key}" if field else str(key)
        try:
            nodes.append(parse(text, declared, path))
        except ProblemError as err:
            issues.extend(err.issues)
    if issues:
        raise ProblemError(issues)
    return nodes


# --------------------------------------------------------------------------------------------
# Inspection and printing


def _children(node: Node) -> tuple[Node, ...]:
    if isinstance(node, Unary):
        return (node.arg,)
    if isinstance(node, Binary | Compare):
        return (node.left, node.right)
    if isinstance(node, Logic | Call):
        return node.args
    return ()


def names_in(node: Node) -> set[str]:
    """The declared symbols used in ``node`` (named constants such as ``pi`` are not included)."""
    found: set[str] = set()
    stack = [node]
    while stack:
        n = stack.pop()
        if isinstance(n, Name):
            found.add(n.id)
        stack.extend(_children(n))
    return found


def functions_in(node: Node) -> set[str]:
    """The canonical names of the functions called in ``node`` (``abs(x)`` gives ``{"fabs"}``)."""
    found: set[str] = set()
    stack = [node]
    while stack:
        n = stack.pop()
        if isinstance(n, Call):
            found.add(n.func)
        stack.extend(_children(n))
    return found


def to_text(node: Node) -> str:
    """Canonical text of ``node``: fully parenthesized, numbers as ``repr`` (exact), parses back equal."""
    if isinstance(node, Num):
        if node.name is not None:
            return node.name
        s = repr(float(node.value))
        return f"({s})" if s.startswith("-") else s
    if isinstance(node, Name):
        return node.id
    if isinstance(node, Unary):
        arg = to_text(node.arg)
        return f"(not {arg})" if node.op == "not" else f"({node.op}{arg})"
    if isinstance(node, Binary | Compare):
        return f"({to_text(node.left)} {node.op} {to_text(node.right)})"
    if isinstance(node, Logic):
        return "(" + f" {node.op} ".join(to_text(a) for a in node.args) + ")"
    if isinstance(node, Call):
        return f"{node.func}(" + ", ".join(to_text(a) for a in node.args) + ")"
    raise TypeError(f"not an expression node: {node!r}")


# --------------------------------------------------------------------------------------------
# Backends


def to_casadi(node: Node, env: Mapping[str, Any]) -> Any:
    """Build ``node`` as a CasADi expression.

    Parameters
    ----------
    node : Node
    env : mapping of str to casadi.SX, casadi.MX, casadi.DM or float
        A value for every name in ``names_in(node)``.

    Returns
    -------
    casadi.SX, casadi.MX or casadi.DM
        Of the type of the symbols used; a DM when the expression uses none. Comparisons and
        logic are 0/1, ``if_else`` is :func:`casadi.if_else` (nonzero condition = true).
    """
    values: dict[str, Any] = {}

    def lookup(ident: str) -> Any:
        if ident not in values:
            try:
                v = env[ident]
            except KeyError:
                raise KeyError(f"no value for {ident!r} in env") from None
            values[ident] = v if isinstance(v, casadi.SX | casadi.MX | casadi.DM) else casadi.DM(v)
        return values[ident]

    def build(n: Node) -> Any:
        if isinstance(n, Num):
            return casadi.DM(n.value)
        if isinstance(n, Name):
            return lookup(n.id)
        if isinstance(n, Unary):
            a = build(n.arg)
            if n.op == "-":
                return -a
            if n.op == "+":
                return a
            return casadi.logic_not(a)
        if isinstance(n, Binary):
            a, b = build(n.left), build(n.right)
            if n.op == "+":
                return a + b
            if n.op == "-":
                return a - b
            if n.op == "*":
                return a * b
            if n.op == "/":
                return a / b
            return a**b
        if isinstance(n, Compare):
            return _CASADI_COMPARE[n.op](build(n.left), build(n.right))
        if isinstance(n, Logic):
            combine = casadi.logic_and if n.op == "and" else casadi.logic_or
            return functools.reduce(combine, [build(a) for a in n.args])
        if isinstance(n, Call):
            return _CASADI_CALLS[n.func](*[build(a) for a in n.args])
        raise TypeError(f"not an expression node: {n!r}")

    return build(node)


def to_numpy(node: Node, env: Mapping[str, Any]) -> np.ndarray | float:
    """Evaluate ``node`` with numpy, elementwise over arrays.

    Parameters
    ----------
    node : Node
    env : mapping of str to float or array_like
        A value for every name in ``names_in(node)``; all values must broadcast together.

    Returns
    -------
    numpy.ndarray or float
        The value, broadcast to the common shape of all ``env`` values (so a constant expression
        evaluated over a time grid gives an array); a float when that shape is ``()``. IEEE rules
        apply without warnings: ``1/x`` at 0 is inf, ``log`` of a negative number is nan.
    """
    values = {k: np.asarray(v, dtype=float) for k, v in env.items()}
    try:
        shape = np.broadcast_shapes(*(v.shape for v in values.values()))
    except ValueError:
        shapes = {k: v.shape for k, v in values.items()}
        raise ValueError(f"env values do not broadcast together: {shapes}") from None

    def ev(n: Node) -> Any:
        if isinstance(n, Num):
            return np.float64(n.value)
        if isinstance(n, Name):
            try:
                return values[n.id]
            except KeyError:
                raise KeyError(f"no value for {n.id!r} in env") from None
        if isinstance(n, Unary):
            return _np_unary(n.op, ev(n.arg))
        if isinstance(n, Binary):
            return _NP_BINARY[n.op](ev(n.left), ev(n.right))
        if isinstance(n, Compare):
            return np.asarray(_NP_COMPARE[n.op](ev(n.left), ev(n.right)), dtype=float)
        if isinstance(n, Logic):
            return _np_logic(n.op, [ev(a) for a in n.args])
        if isinstance(n, Call):
            return _np_call(n.func, [ev(a) for a in n.args])
        raise TypeError(f"not an expression node: {n!r}")

    with np.errstate(all="ignore"):
        result = np.asarray(ev(node), dtype=float)
    if result.shape != shape:
        result = np.array(np.broadcast_to(result, np.broadcast_shapes(result.shape, shape)))
    return float(result) if result.ndim == 0 else result
