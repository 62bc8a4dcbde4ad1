"""Safe parser of the string expressions found in problem files.

The text is parsed by Python's own grammar (``ast.parse`` builds a tree, it runs nothing) and the
tree is then walked with a whitelist: numbers, known names, ``+ - * / ^ **``, parentheses and a
fixed set of functions.  Anything else -- attribute access, subscripts, keyword arguments,
comparisons, unknown names -- is rejected with a message that names the offending token.  User
text is never given to ``eval`` or ``exec``.
"""

from __future__ import annotations

import ast
import io
import math
import tokenize
import unicodedata
from collections.abc import Mapping

import casadi as ca

from ..errors import ExpressionError

FUNCTIONS = {
    "sin": ca.sin,
    "cos": ca.cos,
    "tan": ca.tan,
    "exp": ca.exp,
    "log": ca.log,
    "sqrt": ca.sqrt,
    "tanh": ca.tanh,
    "sinh": ca.sinh,
    "cosh": ca.cosh,
    "abs": ca.fabs,
    "sign": ca.sign,
    "min": ca.fmin,
    "max": ca.fmax,
}
MAX_LENGTH = 10_000
_ARITY = {name: 2 if name in ("min", "max") else 1 for name in FUNCTIONS}

_BINARY = {
    ast.Add: lambda x, y: x + y,
    ast.Sub: lambda x, y: x - y,
    ast.Mult: lambda x, y: x * y,
    ast.Div: lambda x, y: x / y,
    ast.Pow: lambda x, y: x**y,
}


def non_ascii(text: str) -> str | None:
    """The first character of ``text`` outside ASCII, described for a message, or None.

    Python's parser folds identifiers by NFKC: a full-width 'ｘ' or a mathematical-italic '𝑥'
    would silently become the state 'x'.  Names are refused instead, naming the character."""
    for char in text:
        if ord(char) > 127:
            folded = unicodedata.normalize("NFKC", char)
            read_as = f", which Python would read as {folded!r}" if folded != char and folded.isascii() else ""
            return f"the non-ASCII character {char!r} (U+{ord(char):04X}{read_as})"
    return None


def _caret_to_power(text: str) -> str:
    """'^' means power in problem files (the thesis's notation); Python's grammar gives '^' the
    precedence of bitwise xor, below '+', so each '^' operator token is rewritten as '**' first."""
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(text).readline))
    except (tokenize.TokenError, IndentationError, SyntaxError):
        return text  # ast.parse reports the error with its position
    # Line starts as tokenize sees lines ('\n' only; str.splitlines also splits on \f, \x85, ...).
    line_starts = [0]
    for line in io.StringIO(text):
        line_starts.append(line_starts[-1] + len(line))
    carets = [line_starts[tok.start[0] - 1] + tok.start[1] for tok in tokens
              if tok.type == tokenize.OP and tok.string == "^"]
    for offset in reversed(carets):
        text = text[:offset] + "**" + text[offset + 1:]
    return text


def _token(node: ast.AST, text: str) -> str:
    segment = ast.get_source_segment(text, node)
    return segment if segment else type(node).__name__


def parse_expression(text: str, symbols: Mapping[str, object], *, where: str = "expression"):
    """Turn ``text`` into a CasADi expression over ``symbols``.

    Parameters
    ----------
    text : str
        For instance ``"mu*(1 - x^2)*v - x"``.
    symbols : mapping
        Allowed names and the CasADi symbols (or numbers) they stand for.
    where : str
        What the expression is, for error messages (e.g. ``"model.rhs.v"``).
    """
    if not isinstance(text, str):
        raise ExpressionError(f"{where} must be a string expression, got {type(text).__name__}")
    stripped = text.strip()
    if not stripped:
        raise ExpressionError(f"{where} is empty; expected an expression such as 'v' or '-k*x'")
    if len(stripped) > MAX_LENGTH:
        raise ExpressionError(f"{where}: expression of {len(stripped)} characters; at most {MAX_LENGTH} are accepted")
    odd = non_ascii(stripped)
    if odd:
        raise ExpressionError(f"{where}: {stripped[:60]!r} has {odd}; expressions and names must be ASCII")
    source = _caret_to_power(stripped)
    try:
        tree = ast.parse(source, mode="eval")
    except (RecursionError, MemoryError):
        raise ExpressionError(f"{where}: expression nested too deeply") from None
    except SyntaxError as err:
        near = f" near {source[err.offset - 1:]!r}" if err.offset else ""
        raise ExpressionError(f"{where}: cannot parse {stripped!r}{near}") from None

    def walk(node: ast.AST):
        if isinstance(node, ast.Expression):
            return walk(node.body)
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise ExpressionError(f"{where}: {_token(node, source)!r} is not a number")
            return _finite(float(node.value), node)
        if isinstance(node, ast.Name):
            if node.id in symbols:
                return symbols[node.id]
            if node.id in FUNCTIONS:
                raise ExpressionError(f"{where}: function {node.id!r} must be called, as {node.id}(...)")
            allowed = ", ".join(sorted(symbols))
            raise ExpressionError(f"{where}: unknown name {node.id!r}; expected one of: {allowed}")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _finite(_BINARY[type(node.op)](walk(node.left), walk(node.right)), node)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            operand = walk(node.operand)
            return -operand if isinstance(node.op, ast.USub) else operand
        if isinstance(node, ast.Call):
            name = node.func.id if isinstance(node.func, ast.Name) else None
            if name not in FUNCTIONS:
                raise ExpressionError(
                    f"{where}: call of {_token(node.func, source)!r} is not allowed; "
                    f"allowed functions: {', '.join(FUNCTIONS)}"
                )
            if node.keywords:
                raise ExpressionError(f"{where}: keyword arguments are not allowed in {name}(...)")
            if len(node.args) != _ARITY[name]:
                raise ExpressionError(f"{where}: {name}() takes {_ARITY[name]} argument(s), got {len(node.args)}")
            return FUNCTIONS[name](*[walk(arg) for arg in node.args])
        raise ExpressionError(f"{where}: {_token(node, source)!r} is not allowed in an expression")

    def _finite(value, node):
        # Constant folding of numbers happens here, in Python: it must stay real and finite.
        if isinstance(value, complex) or (isinstance(value, float) and not math.isfinite(value)):
            raise ExpressionError(f"{where}: {_token(node, source)!r} does not give a finite real number")
        return value

    try:
        return walk(tree)
    except (ArithmeticError, RecursionError, MemoryError) as err:
        raise ExpressionError(f"{where}: cannot evaluate {stripped[:60]!r}: {err.__class__.__name__}") from None


def singular_at_zero(text: str, states) -> list[tuple[str, str]]:
    """Parts of ``text`` whose derivative can be infinite where the states are 0, as (part, why)
    pairs, the part written the way Python's grammar read it (fully parenthesised): a power of a
    state expression whose exponent is below 1 (but not 0) or depends on the variables, ``sqrt`` or
    ``log`` of one, and a division by one.  It names what to look at when a model's Jacobian at
    y = 0 is not finite: ``50*x1** - 0.5*v1`` parses, as ``50 * x1 ** (-0.5) * v1``, which is
    rarely what was meant."""
    try:
        tree = ast.parse(_caret_to_power(text.strip()), mode="eval")
    except (SyntaxError, RecursionError, MemoryError):
        return []
    states = set(states)

    def uses_state(node) -> bool:
        return any(isinstance(n, ast.Name) and n.id in states for n in ast.walk(node))

    def constant(node):
        if any(isinstance(n, ast.Name) for n in ast.walk(node)):
            return None
        try:
            return float(parse_expression(ast.unparse(node), {}))
        except ExpressionError:
            return None

    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow) and uses_state(node.left):
            exponent = constant(node.right)
            if exponent is None:
                found.append((ast.unparse(node), "a power whose exponent depends on the variables; its derivative "
                                                 "holds the log of the base"))
            elif exponent < 1 and exponent != 0:
                found.append((ast.unparse(node), f"a power of a state with exponent {exponent:g}, whose derivative "
                                                 "is infinite at 0"))
        elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) and uses_state(node.right):
            found.append((ast.unparse(node), "a division by a state expression, 0 at y = 0"))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("sqrt", "log")
              and any(uses_state(arg) for arg in node.args)):
            found.append((ast.unparse(node), f"{node.func.id} of a state expression, singular at 0"))
    return found
