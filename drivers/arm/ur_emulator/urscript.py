"""The URScript subset the emulated controller runs: a line parser and a cooperative interpreter.

A program is ``def name(): ... end`` (or one statement, sent alone). Inside it: assignments (``global`` /
``local`` prefixes accepted), ``if/elif/else``, ``while COND:``, ``thread name(): ... end`` definitions,
``h = run name()``, ``kill h``, ``join h``, ``halt``, ``enter_critical`` / ``exit_critical`` and calls of
the functions in :data:`STATEMENT_FUNCS`. Expressions are literals, names, lists, indexing, arithmetic,
comparisons, ``and/or/not`` and the functions in :data:`VALUE_FUNCS`. Anything else fails to compile, as
an unknown function does on the robot.

Timing is the controller's: each URScript thread is a Python generator that runs until it must wait for
a later controller cycle. ``servoj`` blocks its thread for its ``t`` (one cycle at 0.002 s), ``movej``
until the move is finished, ``stopj`` until the arm stands, ``sleep`` for its time and ``sync()`` until
the next cycle -- so a loop that runs ``movej`` does not see a new command before the move ends, exactly
as on a real controller. A thread that runs too many statements without waiting is a runtime error (a
real controller stops such a program as well). A program ends when its main thread does; ending (or a
new program replacing it) ends its threads.

The functions the program calls are provided by a :class:`ScriptHost` (the emulator).
"""

from __future__ import annotations

import ast
import math
import operator
import re
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, Protocol

#: functions that are statements (they act on the robot and may block the thread)
STATEMENT_FUNCS = {"servoj", "movej", "stopj", "freedrive_mode", "end_freedrive_mode", "protective_stop", "sync",
                   "sleep", "textmsg", "write_output_integer_register", "write_output_float_register",
                   "write_output_boolean_register", "set_tcp", "set_payload", "enter_critical", "exit_critical"}
#: functions with a value
VALUE_FUNCS = {"read_input_integer_register", "read_input_float_register", "read_input_boolean_register",
               "get_actual_joint_positions", "get_target_joint_positions", "get_actual_tcp_pose", "norm"}
#: statements executed by one thread within one controller cycle before it counts as an infinite loop
MAX_STATEMENTS_PER_CYCLE = 20_000

Wait = Callable[[], bool]
_POSE_LITERAL = re.compile(r"(?<![A-Za-z0-9_])p\[")


class ScriptError(Exception):
    """The program does not compile, or failed at run time, on this (emulated) controller."""


@dataclass
class Stmt:
    kind: str  # assign | call | if | while | run | kill | join | halt
    line: int
    target: str = ""
    expr: ast.expr | None = None
    branches: list[tuple[ast.expr | None, list[Stmt]]] = field(default_factory=list)
    body: list[Stmt] = field(default_factory=list)
    scope: str = ""  # "global" | "local" | "" for assignments


@dataclass
class Parsed:
    name: str
    stmts: list[Stmt]
    threads: dict[str, list[Stmt]]


_ALLOWED = (ast.Expression, ast.Constant, ast.Name, ast.Load, ast.List, ast.UnaryOp, ast.USub, ast.UAdd, ast.Not,
            ast.BinOp, ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Mod, ast.BoolOp, ast.And, ast.Or, ast.Compare, ast.Eq,
            ast.NotEq, ast.Lt, ast.LtE, ast.Gt, ast.GtE, ast.Subscript, ast.keyword)


def _check_expr(node: ast.AST, lineno: int) -> None:
    for n in ast.walk(node):
        if isinstance(n, _ALLOWED):
            continue
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name):
            if n.func.id in VALUE_FUNCS | STATEMENT_FUNCS:
                continue
            raise ScriptError(f"line {lineno}: {n.func.id}() is not a function this controller knows")
        raise ScriptError(f"line {lineno}: unsupported URScript construct {ast.dump(n)[:60]}")


def _parse_expr(text: str, lineno: int) -> ast.expr:
    # a pose literal p[x, y, z, rx, ry, rz] is a list of six numbers here ('p[' is always a pose in URScript)
    src = _POSE_LITERAL.sub("[", text.strip())
    try:
        node = ast.parse(src, mode="eval")
    except SyntaxError as exc:
        raise ScriptError(f"line {lineno}: syntax error in {text.strip()!r}") from exc
    _check_expr(node, lineno)
    return node.body


def parse_program(text: str) -> tuple[str, list[Stmt]]:
    """Parse one program -> (name, main statements); see :func:`parse` for the thread definitions too."""
    p = parse(text)
    return p.name, p.stmts


def parse(text: str) -> Parsed:
    """Parse one program (``def name(): ... end`` or a single statement)."""
    lines = [(i + 1, ln.split("#", 1)[0].rstrip()) for i, ln in enumerate(text.splitlines())]
    lines = [(i, ln.strip()) for i, ln in lines if ln.strip()]
    if not lines:
        raise ScriptError("empty program")
    name = "<command>"
    if lines[0][1].startswith("def "):
        head = lines[0][1]
        if not (head.endswith("():") and head[4:-3].isidentifier()):
            raise ScriptError(f"line {lines[0][0]}: expected 'def name():', got {head!r}")
        name = head[4:-3]
        if lines[-1][1] != "end":
            raise ScriptError(f"program {name}: missing 'end'")
        lines = lines[1:-1]
    threads: dict[str, list[Stmt]] = {}
    pos = 0

    def expect_end(ln: int) -> None:
        nonlocal pos
        if pos >= len(lines) or lines[pos][1] != "end":
            raise ScriptError(f"line {ln}: block without 'end'")
        pos += 1

    def block(stop: tuple[str, ...], top: bool) -> list[Stmt]:
        nonlocal pos
        out: list[Stmt] = []
        while pos < len(lines):
            ln, s = lines[pos]
            if s in stop or any(s.startswith(w) for w in stop if w != "end"):
                return out
            pos += 1
            if s.startswith("thread ") and s.endswith("():"):
                tname = s[7:-3].strip()
                if not tname.isidentifier():
                    raise ScriptError(f"line {ln}: expected 'thread name():', got {s!r}")
                if not top:
                    raise ScriptError(f"line {ln}: threads are defined at the program's top level")
                threads[tname] = block(("end",), top=False)
                expect_end(ln)
            elif s.startswith("while ") and s.endswith(":"):
                cond = _parse_expr(s[6:-1], ln)
                body = block(("end",), top=False)
                expect_end(ln)
                out.append(Stmt("while", ln, expr=cond, body=body))
            elif s.startswith("if ") and s.endswith(":"):
                st = Stmt("if", ln)
                cond: ast.expr | None = _parse_expr(s[3:-1], ln)
                while True:
                    body = block(("elif ", "else:", "end"), top=False)
                    st.branches.append((cond, body))
                    if pos >= len(lines):
                        raise ScriptError(f"line {ln}: 'if' without 'end'")
                    nln, nxt = lines[pos]
                    pos += 1
                    if nxt.startswith("elif ") and nxt.endswith(":"):
                        cond = _parse_expr(nxt[5:-1], nln)
                    elif nxt == "else:":
                        cond = None
                    elif nxt == "end":
                        break
                    else:
                        raise ScriptError(f"line {nln}: unexpected {nxt!r}")
                out.append(st)
            elif s in ("halt", "enter_critical", "exit_critical"):
                if s == "halt":
                    out.append(Stmt("halt", ln))
            elif s.startswith(("kill ", "join ")) and s[5:].strip().isidentifier():
                out.append(Stmt(s[:4], ln, target=s[5:].strip()))
            elif _is_assignment(s):
                scope = ""
                for kw in ("global ", "local "):
                    if s.startswith(kw):
                        scope, s = kw.strip(), s[len(kw):]
                tgt, ex = (p.strip() for p in s.split("=", 1))
                if not tgt.isidentifier():
                    raise ScriptError(f"line {ln}: cannot assign to {tgt!r}")
                if ex.startswith("run ") and ex.endswith("()"):
                    tname = ex[4:-2].strip()
                    out.append(Stmt("run", ln, target=tgt, expr=ast.Constant(tname), scope=scope))
                else:
                    out.append(Stmt("assign", ln, target=tgt, expr=_parse_expr(ex, ln), scope=scope))
            else:
                ex = _parse_expr(s, ln)
                if not (isinstance(ex, ast.Call) and isinstance(ex.func, ast.Name)):
                    raise ScriptError(f"line {ln}: expected a statement, got {s!r}")
                if ex.func.id not in STATEMENT_FUNCS:
                    raise ScriptError(f"line {ln}: {ex.func.id}() is not a statement this controller knows")
                out.append(Stmt("call", ln, expr=ex))
        if "end" in stop:
            raise ScriptError("block without 'end'")
        return out

    stmts = block((), top=True)
    for st in _walk(stmts, threads):
        if st.kind == "run" and st.expr.value not in threads:  # type: ignore[union-attr]
            raise ScriptError(f"line {st.line}: run {st.expr.value}(): no such thread")  # type: ignore[union-attr]
    return Parsed(name, stmts, threads)


def _is_assignment(s: str) -> bool:
    head, eq, rest = s.partition("=")
    if not eq or rest.startswith("=") or head.endswith(("!", "<", ">")):
        return False
    head = head.strip()
    for kw in ("global ", "local "):
        if head.startswith(kw):
            head = head[len(kw):].strip()
    return head.isidentifier()


def _walk(stmts: list[Stmt], threads: dict[str, list[Stmt]]) -> Generator[Stmt, None, None]:
    todo = [*stmts, *(s for body in threads.values() for s in body)]
    while todo:
        st = todo.pop()
        yield st
        todo.extend(st.body)
        for _c, b in st.branches:
            todo.extend(b)


def program_complete(text: str) -> bool:
    """Whether ``text`` holds a whole top-level unit (a ``def`` closed by its ``end``, or one statement)."""
    depth = 0
    seen = False
    for raw in text.splitlines():
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        seen = True
        if s.startswith(("def ", "if ", "while ", "thread ")) and s.endswith(":"):
            depth += 1
        elif s == "end":
            depth -= 1
    return seen and depth <= 0


# ---------------------------------------------------------------------------------------- interpreter


class ScriptHost(Protocol):
    """What a program can do to the robot (the emulator implements it)."""

    def call(self, fn: str, args: list[Any], kw: dict[str, Any], line: int) -> Wait | None:
        """Run statement function ``fn``; a returned predicate blocks the thread until it is true."""

    def value(self, fn: str, args: list[Any], line: int) -> Any:
        """The value of function ``fn``."""


_BINOPS: dict[type, Callable[[Any, Any], Any]] = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
    ast.Mod: operator.mod,
}
_CMPOPS: dict[type, Callable[[Any, Any], bool]] = {
    ast.Eq: operator.eq, ast.NotEq: operator.ne, ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt,
    ast.GtE: operator.ge,
}


class _Halt(Exception):
    pass


class _Thread:
    def __init__(self, handle: int, name: str, gen: Generator[None, None, None]) -> None:
        self.handle, self.name, self.gen = handle, name, gen
        self.done = False


class Program:
    """A running program: its threads (main first), its globals, stepped once per controller cycle."""

    def __init__(self, parsed: Parsed, host: ScriptHost) -> None:
        self.name = parsed.name
        self.parsed = parsed
        self.host = host
        self.globals: dict[str, Any] = {}
        self.threads: list[_Thread] = []
        self._next_handle = 1
        self._count = 0
        self.finished = False
        self._spawn("<main>", parsed.stmts, is_main=True)

    def _spawn(self, name: str, body: list[Stmt], is_main: bool = False) -> int:
        h = self._next_handle
        self._next_handle += 1
        scope: dict[str, Any] | None = None if is_main else {}
        self.threads.append(_Thread(h, name, self._run_body(body, scope)))
        return h

    def _run_body(self, body: list[Stmt], local: dict[str, Any] | None) -> Generator[None, None, None]:
        yield from self._block(body, local)

    def step(self) -> None:
        """Run every thread until it waits for a later cycle; ScriptError on a runtime error."""
        if self.finished:
            return
        main = self.threads[0]
        for th in list(self.threads):
            if th.done or th not in self.threads:
                continue
            self._count = 0
            try:
                next(th.gen)
            except StopIteration:
                th.done = True
            except _Halt:
                self.finished = True
            except (ValueError, TypeError, IndexError, KeyError, ZeroDivisionError, OverflowError) as exc:
                raise ScriptError(f"thread {th.name}: {type(exc).__name__}: {exc}") from exc
            if self.finished:
                break
        self.threads = [t for t in self.threads if not t.done]
        if main.done or self.finished:
            self.finished = True
            self.threads.clear()

    # statements
    def _block(self, stmts: list[Stmt], local: dict[str, Any] | None) -> Generator[None, None, None]:
        for st in stmts:
            self._count += 1
            if self._count > MAX_STATEMENTS_PER_CYCLE:
                raise ScriptError(f"line {st.line}: infinite loop: {MAX_STATEMENTS_PER_CYCLE} statements in one "
                                  "controller cycle without a blocking call (add sync())")
            k = st.kind
            if k == "assign":
                self._assign(st, self._eval(st.expr, local, st.line), local)
            elif k == "if":
                for cond, body in st.branches:
                    if cond is None or self._eval(cond, local, st.line):
                        yield from self._block(body, local)
                        break
            elif k == "while":
                while self._eval(st.expr, local, st.line):
                    yield from self._block(st.body, local)
                    self._count += 1
            elif k == "run":
                self._assign(st, self._spawn(st.expr.value, self.parsed.threads[st.expr.value]), local)  # type: ignore[union-attr]
            elif k == "kill":
                h = self._lookup(st.target, local, st.line)
                for t in self.threads:
                    if t.handle == h and not t.done:
                        t.done = True
                        t.gen.close()
            elif k == "join":
                h = self._lookup(st.target, local, st.line)
                while any(t.handle == h and not t.done for t in self.threads):
                    yield
            elif k == "halt":
                raise _Halt
            else:
                call = st.expr
                assert isinstance(call, ast.Call) and isinstance(call.func, ast.Name)
                args = [self._eval(a, local, st.line) for a in call.args]
                kw = {str(x.arg): self._eval(x.value, local, st.line) for x in call.keywords}
                if call.func.id == "sync":
                    yield
                    continue
                wait = self.host.call(call.func.id, args, kw, st.line)
                if wait is not None:
                    while not wait():
                        yield

    def _assign(self, st: Stmt, value: Any, local: dict[str, Any] | None) -> None:
        if local is None or st.scope == "global" or (st.scope != "local" and st.target in self.globals):
            self.globals[st.target] = value
        else:
            local[st.target] = value

    def _lookup(self, name: str, local: dict[str, Any] | None, line: int) -> Any:
        if local is not None and name in local:
            return local[name]
        if name in self.globals:
            return self.globals[name]
        raise ScriptError(f"line {line}: variable {name!r} is used before it is assigned")

    def _eval(self, node: ast.expr | None, local: dict[str, Any] | None, line: int) -> Any:
        if node is None:
            raise ScriptError(f"line {line}: missing expression")
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.Name):
            if node.id in ("True", "False", "true", "false"):  # URScript accepts both spellings
                return node.id in ("True", "true")
            return self._lookup(node.id, local, line)
        if isinstance(node, ast.List):
            return [self._eval(e, local, line) for e in node.elts]
        if isinstance(node, ast.UnaryOp):
            v = self._eval(node.operand, local, line)
            return -v if isinstance(node.op, ast.USub) else (not v) if isinstance(node.op, ast.Not) else v
        if isinstance(node, ast.BinOp):
            a, b = self._eval(node.left, local, line), self._eval(node.right, local, line)
            if isinstance(a, list) or isinstance(b, list):  # URScript lists do element-wise + and -
                aa, bb = (a if isinstance(a, list) else [a] * len(b)), (b if isinstance(b, list) else [b] * len(a))
                return [_BINOPS[type(node.op)](x, y) for x, y in zip(aa, bb, strict=True)]
            return _BINOPS[type(node.op)](a, b)
        if isinstance(node, ast.BoolOp):
            vals = (self._eval(v, local, line) for v in node.values)
            return all(vals) if isinstance(node.op, ast.And) else any(vals)
        if isinstance(node, ast.Compare):
            left = self._eval(node.left, local, line)
            for op, right_node in zip(node.ops, node.comparators):
                right = self._eval(right_node, local, line)
                if not _CMPOPS[type(op)](left, right):
                    return False
                left = right
            return True
        if isinstance(node, ast.Subscript):
            seq, i = self._eval(node.value, local, line), self._eval(node.slice, local, line)
            return seq[int(i)]
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in VALUE_FUNCS:
            args = [self._eval(a, local, line) for a in node.args]
            if node.func.id == "norm":
                v = args[0]
                return math.sqrt(sum(x * x for x in v)) if isinstance(v, list) else abs(v)
            return self.host.value(node.func.id, args, line)
        raise ScriptError(f"line {line}: cannot evaluate {ast.dump(node)[:60]}")
