"""solvers.expr: hostile strings are refused with the field and the reason; valid ones evaluate the
same in CasADi and numpy; printing parses back to the same tree."""

from __future__ import annotations

import math
import os
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from solvers.errors import ProblemError
from solvers.expr import (
    ALIASES,
    CONSTANTS,
    FUNCTIONS,
    MAX_DEPTH,
    MAX_EXPONENT,
    MAX_LENGTH,
    MAX_NODES,
    Binary,
    Call,
    Compare,
    Logic,
    Name,
    Node,
    Num,
    Unary,
    functions_in,
    names_in,
    parse,
    parse_many,
    to_casadi,
    to_numpy,
    to_text,
)

FIELD = "model.ode.x1"
DECLARED = ["x", "y", "z", "u", "t", "x1", "x2", "u1", "a", "b"]


def refusal(text, names=DECLARED, field=FIELD) -> str:
    """The single reason ``text`` is refused (asserting it is reported under ``field``)."""
    with pytest.raises(ProblemError) as err:
        parse(text, names, field)
    assert len(err.value.issues) == 1, err.value.issues
    path, message = err.value.issues[0]
    assert path == field
    return message


HOSTILE = [
    # code execution and introspection
    ("__import__('os').system('echo pwned')", "attribute access is not allowed"),
    ("__import__('os')", "names beginning with '__' are not allowed: '__import__'"),
    ("__builtins__", "names beginning with '__' are not allowed: '__builtins__'"),
    ("x.__class__", "attribute access is not allowed: 'x.__class__'"),
    ("x.real", "attribute access is not allowed: 'x.real'"),
    ("().__class__.__bases__", "attribute access is not allowed: '().__class__.__bases__'"),
    ("math.sin(x)", "write sin(...) without a prefix"),
    ("lambda: 1", "lambda is not allowed"),
    ("(lambda: 1)()", "calls must name a function"),
    ("[i for i in range(3)]", "comprehensions are not allowed"),
    ("{i: i for i in x}", "comprehensions are not allowed"),
    ("{i for i in x}", "comprehensions are not allowed"),
    ("(i for i in x)", "comprehensions are not allowed"),
    ('f"{x}"', "f-strings are not allowed"),
    ('"abc"', "string constants are not allowed"),
    ("b'x'", "string constants are not allowed"),
    ("'\\d'", "string constants are not allowed"),
    ("x[0]", "subscripts are not allowed: 'x[0]'"),
    ("x[1:2]", "subscripts are not allowed"),
    ("open('f')", "unknown function 'open'"),
    ("getattr(x, 'y')", "unknown function 'getattr'"),
    ("exec('1')", "unknown function 'exec'"),
    ("eval('1')", "unknown function 'eval'"),
    ("compile('1', 'f', 'eval')", "unknown function 'compile'"),
    ("await x", "await is not allowed"),
    ("(yield x)", "yield is not allowed"),
    # statements and assignments
    ("x = 1", "assignments are not allowed: 'x = 1'"),
    ("x += 1", "assignments are not allowed"),
    ("(y := 1)", "assignments are not allowed (':=')"),
    ("x; y", "only one expression is allowed, found 2 statements"),
    ("x\n+ y", "wrap an expression that spans lines in parentheses"),
    ("import os", "statements are not allowed: 'import os'"),
    ("if x: y", "statements are not allowed"),
    # syntax the language leaves out
    ("x if y else z", "write if_else(c, a, b)"),
    ("x ^ 2", "use ** for powers ('^' is bitwise xor in Python syntax)"),
    ("x // y", "'//' is not allowed: write floor(a / b)"),
    ("x % y", "'%' is not allowed: write fmod(a, b)"),
    ("x @ y", "'@' (matrix multiplication) is not allowed"),
    ("x & y", "'&' (bitwise and) is not allowed"),
    ("x | y", "'|' (bitwise or) is not allowed"),
    ("x << 2", "'<<' (bit shift) is not allowed"),
    ("~x", "'~' (bitwise not) is not allowed"),
    ("x is y", "'is' is not allowed"),
    ("x in y", "'in' is not allowed"),
    ("(1, 2)", "tuples are not allowed"),
    ("[x]", "lists are not allowed"),
    ("{x}", "sets are not allowed"),
    ("{1: 2}", "dicts are not allowed"),
    ("sin(*x)", "starred arguments are not allowed"),
    ("sin(x=1)", "keyword arguments are not allowed: 'sin(x=1)'"),
    ("sin(**x)", "keyword arguments are not allowed"),
    # constants
    ("1j*x", "complex numbers are not allowed: '1j'"),
    ("...", "'...' is not allowed"),
    ("None", "None is not allowed"),
    ("True", "boolean constants are not allowed: write 1 instead of True"),
    ("x * False", "write 0 instead of False"),
    ("1e400", "numbers must be finite"),
    ("inf", "'inf' is not allowed: numbers must be finite"),
    ("nan * x", "'nan' is not allowed"),
    ("1" + "0" * 400, "number too large"),
    ("1" + "0" * 5000, "number too large"),
    ("1/0", "constant part '1/0' is not a finite number (it evaluates to inf)"),
    ("x + log(0)", "constant part 'log(0)' is not a finite number"),
    ("sqrt(-1) * x", "constant part 'sqrt(-1)' is not a finite number (it evaluates to nan)"),
    ("1e300**2 * x", "constant part '1e300**2' is not a finite number"),
    # powers
    ("x ** 1e9", "exponent 1e9 exceeds 64"),
    ("x ** -65", "exponent -65 exceeds 64"),
    ("10 ** 400", "exponent 400 exceeds 64"),
    ("9**9**9", "exponent 9**9 (= 387420489) exceeds 64"),
    ("x ** (2 ** 7)", "exponent 2 ** 7 (= 128) exceeds 64"),
    # size
    ("(" * 500 + "x" + ")" * 500, "too deeply nested"),
    ("-" * 10000 + "x", "expression too long (10001 characters, limit 10000)"),
    ("-" * 5000 + "x", "too deeply nested"),
    ("-" * 9000 + "x", "too deeply nested"),
    ("sin(" * 101 + "x" + ")" * 101, "too deeply nested"),
    ("x" + "+x" * 100, "too deeply nested"),
    ("x" + "+x" * 4000, "too deeply nested"),
    ("x" * 20_000, "expression too long (20000 characters, limit 10000)"),
    ("+".join(["(" + "+".join(["x"] * 50) + ")"] * 90), "too large (8999 nodes, limit 5000)"),
    # names and functions
    ("xx", "unknown name 'xx' (did you mean 'x'"),
    ("X1 + 1", "unknown name 'X1' (did you mean 'x1'"),
    ("qwerty", "unknown name 'qwerty'"),
    ("foo(x)", "unknown function 'foo'"),
    ("sinn(x)", "unknown function 'sinn' (did you mean 'sin'"),
    ("sin(x, y)", "sin takes 1 argument, got 2"),
    ("atan2(x)", "atan2 takes 2 arguments, got 1"),
    ("min(x, y, z)", "min takes 2 arguments, got 3"),
    ("if_else(x, y)", "if_else takes 3 arguments, got 2"),
    ("sin", "'sin' is a function: call it as sin(...)"),
    ("x(1)", "calls must name a function: 'x' is a symbol, not a function"),
    ("pi(2)", "calls must name a function: 'pi' is a constant"),
    ("2(x)", "calls must name a function"),
    ("sin(x)(y)", "calls must name a function"),
    # broken text
    ("sin(x", "syntax error at column 4: '(' was never closed"),
    ("sin(x))", "syntax error at column 7: unmatched ')'"),
    ("x +", "syntax error at column 4"),
    ("x +* 2", "syntax error at column 4"),
    ("(x\n+", "syntax error at line"),
    ("", "empty expression"),
    ("   \n\t ", "empty expression"),
    ("# only a comment", "empty expression"),
    ("x\x00", "NUL"),
    ("x − 1", "syntax error"),  # a Unicode minus sign
]


@pytest.mark.parametrize(("text", "reason"), HOSTILE, ids=[repr(t[:30]) for t, _ in HOSTILE])
def test_hostile_or_broken_text_is_refused_with_the_reason(text, reason):
    message = refusal(text)
    assert reason in message


@pytest.mark.parametrize(
    "template",
    [
        "__import__('os').system('touch {m}')",
        "__import__('pathlib').Path('{m}').touch()",
        "open('{m}', 'w')",
        "exec(\"open('{m}', 'w')\")",
        "eval(\"open('{m}', 'w')\")",
        "[open('{m}', 'w') for _ in (1,)]",
        "(lambda: open('{m}', 'w'))()",
        "x.__class__.__base__.__subclasses__()",
        "f\"{{open('{m}', 'w')}}\"",
    ],
)
def test_payloads_have_no_effect(tmp_path, template):
    marker = tmp_path / "pwned"
    text = template.format(m=marker)
    refusal(text)
    assert not marker.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("value", [None, 3, 2.5, b"x", ["x"], {"x": 1}])
def test_non_string_input_is_refused(value):
    assert "must be a string" in refusal(value)


def test_field_defaults_to_the_document():
    with pytest.raises(ProblemError) as err:
        parse("xx", ["x1"])
    assert err.value.issues == [("", "unknown name 'xx' (did you mean 'x1'?)")]
    assert err.value.as_list() == [{"path": "", "message": "unknown name 'xx' (did you mean 'x1'?)"}]


def test_limits_are_inclusive():
    # length: exactly MAX_LENGTH characters is fine, surrounding whitespace does not count
    long_name = "a" * MAX_LENGTH
    assert parse(f"  {long_name}\n", [long_name]) == Name(long_name)
    assert "too long" in refusal("a" * (MAX_LENGTH + 1), ["a" * (MAX_LENGTH + 1)])
    # depth: MAX_DEPTH levels (99 minus signs on a name) is fine, one more is not
    assert names_in(parse("-" * (MAX_DEPTH - 1) + "x", ["x"])) == {"x"}
    assert "too deeply nested" in refusal("-" * MAX_DEPTH + "x")
    assert names_in(parse("x" + "+x" * (MAX_DEPTH - 1), ["x"])) == {"x"}
    # brackets alone do not nest the tree
    assert parse("(" * 150 + "x" + ")" * 150, ["x"]) == Name("x")
    # nodes: a balanced tree of MAX_NODES nodes is fine
    leaves = ["x"] * ((MAX_NODES + 1) // 2)
    while len(leaves) > 1:
        leaves = [f"({a}+{b})" for a, b in zip(leaves[::2], leaves[1::2], strict=False)] + (
            [leaves[-1]] if len(leaves) % 2 else []
        )
    assert len(leaves[0]) <= MAX_LENGTH
    assert names_in(parse(leaves[0], ["x"])) == {"x"}
    # exponents
    assert parse(f"x ** {MAX_EXPONENT:g}", ["x"]) == Binary("**", Name("x"), Num(MAX_EXPONENT))
    assert parse(f"x ** -{MAX_EXPONENT:g}", ["x"]) == Binary("**", Name("x"), Num(-MAX_EXPONENT))
    assert "exceeds 64" in refusal("x ** 64.5")
    assert parse("x ** y", ["x", "y"]) == Binary("**", Name("x"), Name("y"))  # symbolic: allowed
    assert parse("2 ** 64", []) == Binary("**", Num(2.0), Num(64.0))


# --------------------------------------------------------------------------------------------
# Valid expressions in both backends

VALUES = {"x": 0.7, "y": -1.3, "u": 2.0, "t": 1.5, "a": -0.5, "b": 3.0, "x1": 0.2, "x2": -0.4, "u1": 1.1}
V = VALUES
VALID = [
    ("a*x1 + b*x2*u1", V["a"] * V["x1"] + V["b"] * V["x2"] * V["u1"]),
    ("cos(y)*sin(x)", math.cos(V["y"]) * math.sin(V["x"])),
    ("pi*sin(0.4*t)", math.pi * math.sin(0.4 * V["t"])),
    ("e ** 2", math.e**2),
    ("if_else(x > 0, x**2, -x)", V["x"] ** 2),
    ("if_else(y > 0, y**2, -y)", -V["y"]),
    ("(a*cos(x) + b*sin(x))/cos(y)", (V["a"] * math.cos(V["x"]) + V["b"] * math.sin(V["x"])) / math.cos(V["y"])),
    ("-2**2", -4.0),
    ("(-2)**2", 4.0),
    ("2**-1", 0.5),
    ("x**3 - 2*x + 1", V["x"] ** 3 - 2 * V["x"] + 1),
    ("1 - x / y / u", 1 - V["x"] / V["y"] / V["u"]),
    ("2 ** 3 ** 2", 512.0),
    ("+x", V["x"]),
    ("abs(y) + fabs(y)", 2 * abs(V["y"])),
    ("min(x, y) + max(x, y)", V["x"] + V["y"]),
    ("fmin(u, 1) * fmax(u, 1)", 1.0 * 2.0),
    ("sign(y) + sign(x) + sign(0)", 0.0),
    ("atan2(y, x)", math.atan2(V["y"], V["x"])),
    ("hypot(3, 4) * x", 5 * V["x"]),
    ("fmod(-7, 3) + fmod(7, 3)", -1.0 + 1.0),
    ("floor(y) + ceil(y)", -2.0 + -1.0),
    ("tan(x) + asin(x1) + acos(x1) + atan(y)", math.tan(0.7) + math.asin(0.2) + math.acos(0.2) + math.atan(-1.3)),
    ("sinh(x) + cosh(x) + tanh(x)", math.sinh(0.7) + math.cosh(0.7) + math.tanh(0.7)),
    ("asinh(y) + acosh(u) + atanh(x1)", math.asinh(-1.3) + math.acosh(2.0) + math.atanh(0.2)),
    (
        "exp(x) + expm1(x1) + log(u) + log1p(x1) + sqrt(u)",
        math.exp(0.7) + math.expm1(0.2) + math.log(2) + math.log1p(0.2) + math.sqrt(2),
    ),
    ("log10(u)", math.log10(2.0)),
    ("x > 0", 1.0),
    ("x < 0", 0.0),
    ("x >= 0.7", 1.0),
    ("x <= 0.5", 0.0),
    ("u == 2", 1.0),
    ("u != 2", 0.0),
    ("0 < x < 1", 1.0),
    ("0 < x < 0.5", 0.0),
    ("y < x < u < 3", 1.0),
    ("x > 0 and y > 0", 0.0),
    ("x > 0 or y > 0", 1.0),
    ("not y > 0", 1.0),
    ("not x", 0.0),
    ("x and u", 1.0),  # logical: 1, not Python's 'u'
    ("0 or y", 1.0),
    ("10 * (x > 0) - (y > 0)", 10.0),
    ("if_else(x > 0 and u > 1, 1, 2) + if_else(0, 5, 7)", 8.0),
    ("1_000 * x + 0x10", 700.0 + 16.0),
    ("(x\n + y)", V["x"] + V["y"]),
    ("  x + y  # a comment", V["x"] + V["y"]),
]


def casadi_value(node: Node, values: dict[str, float]) -> float:
    symbols = {k: ca.SX.sym(k) for k in values}
    f = ca.Function("f", list(symbols.values()), [to_casadi(node, symbols)])
    return float(f(*values.values()))


@pytest.mark.parametrize(("text", "expected"), VALID, ids=[t for t, _ in VALID])
def test_valid_expressions_evaluate_in_both_backends(text, expected):
    node = parse(text, VALUES)
    assert casadi_value(node, VALUES) == pytest.approx(expected, rel=1e-12, abs=1e-12)
    value = to_numpy(node, VALUES)
    assert isinstance(value, float)
    assert value == pytest.approx(expected, rel=1e-12, abs=1e-12)
    assert float(to_casadi(node, VALUES)) == pytest.approx(expected, rel=1e-12, abs=1e-12)  # DM path
    # printing is canonical and parses back to the same tree
    assert str(node) == to_text(node)
    assert parse(to_text(node), VALUES) == node


def test_to_numpy_is_vectorized_and_broadcasts():
    t = np.linspace(0.0, 10.0, 101)
    ref = to_numpy(parse("pi*sin(0.4*t)", ["t"]), {"t": t})
    np.testing.assert_allclose(ref, np.pi * np.sin(0.4 * t), rtol=1e-15)
    # a constant evaluated over a grid has the grid's shape; a fresh writable array
    const = to_numpy(parse("2 + a", ["t", "a"]), {"t": t, "a": 1.0})
    assert isinstance(const, np.ndarray) and const.shape == t.shape and const.flags.writeable
    np.testing.assert_array_equal(const, 3.0)
    # if_else, comparisons and logic elementwise
    x = np.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    v = to_numpy(parse("if_else(x > 0, x**2, -x) + (abs(x) < 1 and x != 0)", ["x"]), {"x": x})
    np.testing.assert_array_equal(v, [2.0, 1.5, 0.0, 1.25, 4.0])
    # broadcasting of a row against a column
    grid = to_numpy(parse("x * y", ["x", "y"]), {"x": np.arange(3.0)[:, None], "y": np.arange(4.0)})
    assert grid.shape == (3, 4)
    with pytest.raises(ValueError, match="broadcast"):
        to_numpy(parse("x", ["x", "y"]), {"x": np.zeros(3), "y": np.zeros(4)})
    with pytest.raises(KeyError, match="'y'"):
        to_numpy(parse("x + y", ["x", "y"]), {"x": 1.0})


def test_ieee_results_without_warnings():
    node = parse("1/x + sqrt(x) + 0 * log(x)", ["x"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        v = to_numpy(node, {"x": np.array([0.0, -1.0, 1.0])})
    assert np.isnan(v[0]) and np.isnan(v[1]) and v[2] == 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert to_numpy(parse("1/x", ["x"]), {"x": 0.0}) == math.inf


def test_to_casadi_types():
    node = parse("if_else(x > 0, x**2, 3) + (x == 2) + pi", ["x"])
    sx, mx = ca.SX.sym("x"), ca.MX.sym("x")
    assert isinstance(to_casadi(node, {"x": sx}), ca.SX)
    assert isinstance(to_casadi(node, {"x": mx}), ca.MX)
    dm = to_casadi(node, {"x": 2.0})
    assert isinstance(dm, ca.DM) and float(dm) == pytest.approx(4 + 1 + math.pi)
    assert isinstance(to_casadi(parse("1", []), {}), ca.DM)
    f = ca.Function("f", [mx], [to_casadi(node, {"x": mx})])
    assert float(f(-1.0)) == pytest.approx(3 + math.pi)
    # derivatives flow through
    x = ca.SX.sym("x")
    d = ca.Function("d", [x], [ca.jacobian(to_casadi(parse("x**3 + sin(x)", ["x"]), {"x": x}), x)])
    assert float(d(0.5)) == pytest.approx(3 * 0.25 + math.cos(0.5))
    with pytest.raises(KeyError, match="'y'"):
        to_casadi(parse("x + y", ["x", "y"]), {"x": sx})


# --------------------------------------------------------------------------------------------
# The tree


def test_tree_shapes():
    assert parse("abs(x) + min(x, 1)", ["x"]) == Binary(
        "+", Call("fabs", (Name("x"),)), Call("fmin", (Name("x"), Num(1.0)))
    )
    assert parse("a < b <= c", "abc") == Logic(
        "and", (Compare("<", Name("a"), Name("b")), Compare("<=", Name("b"), Name("c")))
    )
    assert parse("a and b and c", "abc") == Logic("and", (Name("a"), Name("b"), Name("c")))
    assert parse("not -a", "a") == Unary("not", Unary("-", Name("a")))
    assert parse("-2.5", []) == Num(-2.5)  # a negative literal is one number
    assert parse("pi", []) == Num(math.pi, "pi")
    assert parse("e", ["e"]) == Name("e")  # a declared name shadows the constant
    assert to_text(parse("pi*sin(0.4*t)", ["t"])) == "(pi * sin((0.4 * t)))"
    assert to_text(parse("1 < x < 2", ["x"])) == "((1.0 < x) and (x < 2.0))"
    assert to_text(parse("x ** -2", ["x"])) == "(x ** (-2.0))"
    assert to_text(parse("if_else(not x, -x, x)", ["x"])) == "if_else((not x), (-x), x)"
    node = parse("x + 1", ["x"])
    assert hash(node) == hash(parse("x+1", ["x"]))
    with pytest.raises(AttributeError):
        node.op = "-"  # type: ignore[misc]


def test_names_and_functions_in():
    node = parse("a*x1 + sign(x2)*max(u1, 0) - abs(pi*t) + if_else(t > 1, e, log10(x1))", DECLARED)
    assert names_in(node) == {"a", "x1", "x2", "u1", "t"}  # pi and e are constants
    assert functions_in(node) == {"sign", "fmax", "fabs", "if_else", "log10"}
    assert names_in(parse("2 * pi", [])) == set()
    assert functions_in(parse("x", ["x"])) == set()
    assert names_in(parse("sin", ["sin"])) == {"sin"}  # a declared name may look like a function


def test_tables_are_consistent():
    assert set(ALIASES.values()) <= set(FUNCTIONS)
    assert set(CONSTANTS) == {"pi", "e"}
    assert FUNCTIONS["fmin"] == FUNCTIONS["fmax"] == 2 and FUNCTIONS["if_else"] == 3
    required = (
        "sin cos tan asin acos atan sinh cosh tanh exp log log10 sqrt atan2 fabs fmin fmax sign if_else floor ceil"
    )
    assert set(required.split()) <= set(FUNCTIONS)
    # every function works in both backends
    for func, arity in FUNCTIONS.items():
        n = arity if isinstance(arity, int) else arity[0]
        args = ", ".join(["1.5" if func == "acosh" else "0.5"] * n)
        node = parse(f"{func}({args}) + 0 * x", ["x"])
        assert casadi_value(node, {"x": 0.25}) == pytest.approx(to_numpy(node, {"x": 0.25}), rel=1e-12), func


def test_parse_many_reports_every_bad_entry():
    names = ["x1", "x2", "u"]
    nodes = parse_many({"x1": "x2", "x2": "-x1 + u"}, names, "model.ode")
    assert nodes == [Name("x2"), Binary("+", Unary("-", Name("x1")), Name("u"))]
    with pytest.raises(ProblemError) as err:
        parse_many({"x1": "x2", "x2": "xx + u", "x3": "sin(", "x4": "u ^ 2"}, names, "model.ode")
    paths = [p for p, _ in err.value.issues]
    assert paths == ["model.ode.x2", "model.ode.x3", "model.ode.x4"]
    messages = dict(err.value.issues)
    assert "unknown name 'xx'" in messages["model.ode.x2"]
    assert "syntax error" in messages["model.ode.x3"]
    assert "use **" in messages["model.ode.x4"]
    with pytest.raises(ProblemError) as err:
        parse_many(["x1", "", "__import__('os')", "u"], iter(names), "outputs")
    assert [p for p, _ in err.value.issues] == ["outputs.1", "outputs.2"]
    assert parse_many([], names, "outputs") == []
    with pytest.raises(TypeError):
        parse_many("x1 + u", names, "outputs")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Random trees: print, parse back, evaluate in both backends

NAMES = ("x", "y", "u", "t")
UNARY_FUNCS = sorted(f for f, n in FUNCTIONS.items() if n == 1)
BINARY_FUNCS = sorted(f for f, n in FUNCTIONS.items() if n == 2)


def _neg(op: str, arg: Node) -> Node:
    # parse reads a minus sign on a plain number as one negative number
    if op == "-" and isinstance(arg, Num) and arg.name is None:
        return Num(-arg.value)
    return Unary(op, arg)


names = st.sampled_from(NAMES).map(Name)
leaves = st.one_of(
    names,
    names,  # names twice as often as numbers, so that fewer sub-trees are constant
    # no tiny magnitudes: 1e-113 ** -2 makes fmod/atan2 ill-conditioned, not wrong
    st.floats(-5, 5, allow_nan=False, allow_infinity=False).filter(lambda v: v == 0 or abs(v) > 1e-3).map(Num),
    st.sampled_from(sorted(CONSTANTS)).map(lambda k: Num(CONSTANTS[k], k)),
)


def _extend(children: st.SearchStrategy[Node]) -> st.SearchStrategy[Node]:
    arithmetic = st.builds(Binary, st.sampled_from(["+", "-", "*", "/"]), children, children)
    exponents = st.one_of(st.sampled_from([-2.0, -1.0, 0.5, 1.0, 2.0, 3.0]).map(Num), names)
    return st.one_of(
        arithmetic,
        arithmetic,
        st.builds(Binary, st.just("**"), children, exponents),
        st.builds(_neg, st.sampled_from(["-", "+", "not"]), children),
        st.builds(Call, st.sampled_from(UNARY_FUNCS), children.map(lambda c: (c,))),
        st.builds(Call, st.sampled_from(UNARY_FUNCS), children.map(lambda c: (c,))),
        st.builds(Call, st.sampled_from(BINARY_FUNCS), st.tuples(children, children)),
        st.builds(Call, st.just("if_else"), st.tuples(children, children, children)),
        st.builds(Compare, st.sampled_from(["<", "<=", ">", ">=", "==", "!="]), children, children),
        st.builds(Logic, st.sampled_from(["and", "or"]), st.lists(children, min_size=2, max_size=3).map(tuple)),
    )


trees = st.recursive(leaves, _extend, max_leaves=12)
POINTS = 16


def _all_subtrees_finite(tree: Node, env: dict) -> np.ndarray:
    ok = np.isfinite(np.broadcast_to(to_numpy(tree, env), (POINTS,)))
    if isinstance(tree, Call) and tree.func == "atan2":
        # the branch cut and the origin: atan2(+-0, x <= 0) hangs on signs of zero that folding loses
        y, x = (np.broadcast_to(to_numpy(a, env), (POINTS,)) for a in tree.args)
        ok = ok & ~((y == 0) & (x <= 0))
    for child in getattr(tree, "args", ()) or ():
        ok = ok & _all_subtrees_finite(child, env)
    for attr in ("arg", "left", "right"):
        child = getattr(tree, attr, None)
        if isinstance(child, Node):
            ok = ok & _all_subtrees_finite(child, env)
    return ok


# derandomized so that CI is reproducible; `make soak` (MPC_SOAK=1) explores 5 000 cases each
FUZZ = 5000 if os.environ.get("MPC_SOAK") == "1" else 300
@settings(max_examples=FUZZ, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees, seed=st.integers(0, 2**32 - 1))
def test_random_trees_round_trip_and_agree(tree, seed):
    text = to_text(tree)
    try:
        back = parse(text, NAMES, "f")
    except ProblemError as err:
        # the only refusal: a part without names that is not finite, such as log(-1.0) or 1/0.0
        assert "is not a finite number" in str(err), (text, str(err))
        assume(False)
    assert back == tree, text
    assert to_text(back) == text
    assert names_in(back) <= set(NAMES)

    symbols = [ca.SX.sym(k) for k in NAMES]
    f = ca.Function("f", symbols, [to_casadi(back, dict(zip(NAMES, symbols)))])
    points = np.random.default_rng(seed).uniform(-3.0, 3.0, size=(len(NAMES), POINTS))
    cas = np.asarray(f.map(POINTS)(*[p.reshape(1, -1) for p in points]), dtype=float).ravel()
    num = to_numpy(back, dict(zip(NAMES, points)))
    assert isinstance(num, np.ndarray) and num.shape == (POINTS,)
    # points where some sub-expression is not finite are left out: there C semantics (NaN < y
    # is 0, fmax ignores NaN) and CasADi's symbolic folding (x <= x is 1) may differ
    both = np.isfinite(cas) & np.isfinite(num) & _all_subtrees_finite(back, dict(zip(NAMES, points)))
    np.testing.assert_allclose(cas[both], num[both], rtol=1e-9, atol=1e-9, err_msg=text)
    # where numpy has a number, CasADi must not have lost it (CasADi may simplify nan away, e.g. 0*x)
    assert not np.any(np.isnan(cas) & np.isfinite(num)), text


PYISH = st.text(alphabet="xyt()+-*/^%<>=!., 0123456789eij_[]{}:;'\"\\abcdfgsnlopqrw\n", max_size=80)


@settings(max_examples=FUZZ, deadline=None)
@given(text=st.one_of(PYISH, st.text(max_size=60)))
def test_arbitrary_text_gives_a_tree_or_a_problem_error(text):
    try:
        node = parse(text, ["x", "y", "t"], "f")
    except ProblemError as err:
        assert err.issues and all(p == "f" and m for p, m in err.issues)
        return
    assert parse(to_text(node), ["x", "y", "t"]) == node
    assert names_in(node) <= {"x", "y", "t"}


def test_parsing_in_many_threads_at_once():
    """The server parses expressions in its request threads: concurrent parses all succeed.
    (Under `make soak`'s load, unserialized ast.parse failed in the server with "SystemError: AST
    constructor recursion depth mismatch"; this in-process run seldom provokes that race, the
    soak's load test is what found it.)"""
    from concurrent.futures import ThreadPoolExecutor

    text = "sin(x) * exp(-y / 2) + (x > 0) * min(t, 3) - abs(y) ** 2 + max(x, y) / (1 + x * x)"
    expected = parse(text, ["x", "y", "t"], "f")
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda _: parse(text, ["x", "y", "t"], "f"), range(4000)))
    assert all(g == expected for g in got)
