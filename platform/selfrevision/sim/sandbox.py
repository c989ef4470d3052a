"""Run model-written policy code against the block world, safely.

Two layers:

1. **A parsed-syntax allow-list** (:func:`check_code`): only plain statements and expressions
   (assignments, loops, ifs, functions and lambdas, comprehensions, calls); no imports,
   classes, ``with``, ``try``, ``global``, ``del`` or ``yield``; no name that starts with ``_``
   (no dunders, no private state); no ``open``/``eval``/``exec``/``getattr``/``globals``/...;
   and attributes only from a short list of list/dict/str methods, which also stops walks
   that need no underscore, such as ``generator.gi_frame.f_back.f_globals``.
2. **A separate process** (:mod:`selfrevision.sim.sandbox_child`) started with ``python -I -S``
   and an empty environment, which limits itself with ``resource.setrlimit`` (CPU seconds,
   address space, no file writes, no processes) before it reads the code, plus a wall-clock
   budget enforced here. Its builtins are a short safe list (no ``__import__``, ``open``, ...).

The allow-list is what keeps code away from Python's internals; the process limits bound the
resources of anything that runs, and a separate process means a crash or a kill cannot take
the evaluation down.

The simulation stays in this (the parent) process and the child sends each primitive call
over a pipe as one JSON line. Why the parent and not the child: pybullet and numpy would have
to fit under the child's memory limit and its CPU limit would then count simulation time;
the child would hold the whole world (and the parent's files) in its address space; and a
killed child would take the scene with it, while here every step it completed stays in the
world, rendered and scored. The wall budget counts only the time the parent waits for the child.

``python -m selfrevision.sim.sandbox FILE [scene=NAME] [key=value ...]`` runs a code file against
a default scene (the first configured one) and prints one JSON object: ``ok``, ``error``,
``steps``, ``final_positions`` (and ``output``, what the code said).
"""

from __future__ import annotations

import ast
import json
import math
import os
import select
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from selfrevision.sim.config import SandboxSettings
from selfrevision.sim.world import ActionError, BlockWorld

CHILD_SCRIPT = Path(__file__).with_name("sandbox_child.py")

_ALLOWED_NODES = (
    ast.Module, ast.Expr, ast.Assign, ast.AugAssign, ast.For, ast.While, ast.If, ast.Break, ast.Continue,
    ast.Pass, ast.FunctionDef, ast.Lambda, ast.Return, ast.arguments, ast.arg, ast.Call, ast.keyword, ast.Name,
    ast.Load, ast.Store, ast.Constant, ast.List, ast.Tuple, ast.Dict, ast.Set, ast.ListComp, ast.SetComp,
    ast.DictComp, ast.GeneratorExp, ast.comprehension, ast.BinOp, ast.UnaryOp, ast.BoolOp, ast.Compare,
    ast.IfExp, ast.Subscript, ast.Slice, ast.Attribute, ast.JoinedStr, ast.FormattedValue, ast.Starred,
    ast.Assert, ast.operator, ast.unaryop, ast.boolop, ast.cmpop,
)
_FORBIDDEN_NAMES = frozenset({
    "open", "eval", "exec", "compile", "getattr", "setattr", "delattr", "hasattr", "globals", "locals",
    "vars", "dir", "input", "breakpoint", "help", "type", "object", "super", "memoryview", "classmethod",
    "staticmethod", "property", "exit", "quit", "print_function", "builtins", "import",
})
_ALLOWED_ATTRIBUTES = frozenset({
    "append", "extend", "insert", "pop", "remove", "index", "count", "sort", "reverse", "copy", "clear",
    "items", "keys", "values", "get", "update", "setdefault",
    "lower", "upper", "strip", "lstrip", "rstrip", "split", "join", "replace", "startswith", "endswith",
    "title", "capitalize", "find",
})


def check_code(code: str, max_chars: int = 20_000) -> list[str]:
    """Why ``code`` may not run (empty when it may): syntax errors and allow-list violations."""
    if len(code) > max_chars:
        return [f"code is {len(code)} characters; the limit is {max_chars}"]
    try:
        tree = ast.parse(code, mode="exec")
    except SyntaxError as exc:
        return [f"syntax error on line {exc.lineno}: {exc.msg}"]
    problems = []
    for node in ast.walk(tree):
        line = getattr(node, "lineno", "?")
        if not isinstance(node, _ALLOWED_NODES):
            problems.append(f"line {line}: {type(node).__name__} is not allowed")
        elif isinstance(node, ast.Name) and (node.id.startswith("_") or node.id in _FORBIDDEN_NAMES):
            problems.append(f"line {line}: the name {node.id!r} is not allowed")
        elif isinstance(node, ast.Attribute) and node.attr not in _ALLOWED_ATTRIBUTES:
            problems.append(f"line {line}: the attribute {node.attr!r} is not allowed")
        elif isinstance(node, ast.FunctionDef) and (node.decorator_list or node.name.startswith("_")):
            problems.append(f"line {line}: function {node.name!r} may not be private or decorated")
        elif isinstance(node, ast.arg) and node.arg.startswith("_"):
            problems.append(f"line {line}: the argument {node.arg!r} is not allowed")
        elif isinstance(node, ast.keyword) and node.arg is not None and node.arg.startswith("_"):
            problems.append(f"line {line}: the keyword {node.arg!r} is not allowed")
    return problems


@dataclass
class SandboxStep:
    index: int
    action: str
    block: str
    target: tuple[float, float] | None
    ok: bool
    error: str | None = None
    image: str | None = None


@dataclass
class SandboxResult:
    ok: bool
    error: str | None = None
    steps: list[SandboxStep] = field(default_factory=list)
    output: list[str] = field(default_factory=list)
    final_positions: dict[str, tuple[float, float]] = field(default_factory=dict)
    calls: int = 0
    wall_s: float = 0.0


class _Stop(Exception):
    """The child broke a rule or a limit: end it and record why."""


class _Session:
    """One child process and the parent's side of the primitive protocol."""

    def __init__(self, world: BlockWorld, settings: SandboxSettings,
                 after_step: Callable[[int], str | None] | None):
        self.world, self.settings, self.after_step = world, settings, after_step
        self.result = SandboxResult(ok=False)
        self.buffer = b""
        self.waited = 0.0
        self.pick_places = 0

    def run(self, code: str) -> SandboxResult:
        with tempfile.TemporaryDirectory(prefix="policy-") as workdir, \
                tempfile.TemporaryFile(dir=workdir) as stderr:
            self.proc = subprocess.Popen(
                [sys.executable, "-I", "-S", "-B", str(CHILD_SCRIPT), str(self.settings.cpu_s),
                 str(self.settings.memory_mb)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, cwd=workdir, env={},
                close_fds=True, start_new_session=True)
            try:
                self._send({"code": code})
                self._serve()
            except _Stop as stop:
                self.result.error = str(stop)
            except (BrokenPipeError, ConnectionResetError):
                self.result.error = self._exit_reason()
            finally:
                if self.proc.poll() is None:
                    self.proc.kill()
                self.proc.wait()
                self.proc.stdin.close()
                self.proc.stdout.close()
        self.result.wall_s = round(self.waited, 3)
        return self.result

    def _send(self, message: dict) -> None:
        self.proc.stdin.write((json.dumps(message) + "\n").encode())
        self.proc.stdin.flush()

    def _read_message(self) -> dict:
        fd = self.proc.stdout.fileno()
        while b"\n" not in self.buffer:
            if len(self.buffer) > self.settings.max_message_bytes:
                raise _Stop(f"the code sent a message over {self.settings.max_message_bytes} bytes")
            left = self.settings.wall_s - self.waited
            if left <= 0:
                raise _Stop(f"wall time limit of {self.settings.wall_s} s exceeded")
            start = time.monotonic()
            ready, _, _ = select.select([fd], [], [], left)
            self.waited += time.monotonic() - start
            if not ready:
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                raise _Stop(self._exit_reason())
            self.buffer += chunk
        line, self.buffer = self.buffer.split(b"\n", 1)
        try:
            message = json.loads(line)
        except ValueError:
            raise _Stop("the child sent something that is not a JSON message") from None
        if not isinstance(message, dict) or not isinstance(message.get("op"), str):
            raise _Stop("the child sent a malformed message")
        return message

    def _exit_reason(self) -> str:
        try:
            code = self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            return "the child stopped answering"
        if code in (-24, -9):  # SIGXCPU at the soft CPU limit, SIGKILL at the hard one
            return f"CPU time limit of {self.settings.cpu_s} s exceeded"
        if code == -25:
            return "the code tried to write a file"
        return f"the child process exited with code {code}"

    def _serve(self) -> None:
        while True:
            message = self._read_message()
            op, args = message["op"], message.get("args", [])
            if op == "done":
                self.result.ok = True
                return
            if op == "error":
                line = message.get("line")
                self.result.error = str(message.get("error"))[:500] + (f" (line {line})" if line else "")
                return
            self.result.calls += 1
            if self.result.calls > self.settings.max_calls:
                raise _Stop(f"more than {self.settings.max_calls} primitive calls")
            try:
                reply = {"result": self._primitive(op, args)}
            except (ActionError, ValueError, TypeError) as exc:
                reply = {"error": str(exc)}
            self._send(reply)

    def _primitive(self, op: str, args: list):
        world = self.world
        if op == "get_obj_names" and not args:
            return world.object_names
        if op == "get_obj_pos" and len(args) == 1 and isinstance(args[0], str):
            x, y, _ = world.world_position(args[0])
            return [round(x, 4), round(y, 4)]
        if op == "denormalize_xy" and len(args) == 1:
            u, v = _pair(args[0])
            return [round(c, 4) for c in world.table_to_world(u, v)]
        if op == "say" and len(args) == 1:
            if len(self.result.output) < 100:
                self.result.output.append(str(args[0])[:500])
            return None
        if op == "pick_place" and len(args) == 2 and isinstance(args[0], str):
            return self._pick_place(args[0], _pair(args[1]))
        raise _Stop(f"unknown primitive call {op!r} with {len(args)} arguments")

    def _pick_place(self, name: str, xy: tuple[float, float]) -> None:
        self.pick_places += 1
        if self.pick_places > self.world.settings.max_steps:
            raise _Stop(f"more than {self.world.settings.max_steps} pick_place calls")
        u, v = self.world.world_to_table(*xy)
        step = SandboxStep(len(self.result.steps) + 1, f"pick_place({name!r}, ({xy[0]:.3f}, {xy[1]:.3f}))",
                           name, (round(u, 4), round(v, 4)), ok=True)
        self.result.steps.append(step)
        try:
            self.world.pick_place(name, xy)
        except ActionError as exc:
            step.ok, step.error = False, str(exc)
            raise
        finally:
            if self.after_step is not None:
                step.image = self.after_step(step.index)


def _pair(value) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2 or not all(isinstance(c, (int, float)) for c in value):
        raise ValueError(f"expected two numbers, got {value!r}")
    if not all(math.isfinite(c) for c in value):
        raise ValueError(f"expected finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


def run_policy_code(code: str, world: BlockWorld, settings: SandboxSettings | None = None,
                    after_step: Callable[[int], str | None] | None = None) -> SandboxResult:
    """Check and run ``code`` against ``world`` (already reset to its scene); never raises for bad code.

    ``after_step(index)`` runs after each executed ``pick_place`` (e.g. to render and save an
    image) and returns what to record as the step's image.
    """
    settings = settings or SandboxSettings()
    problems = check_code(code, settings.max_code_chars)
    if problems:
        result = SandboxResult(ok=False, error="rejected: " + "; ".join(problems[:5]))
    else:
        result = _Session(world, settings, after_step).run(code)
    result.final_positions = world.positions()
    return result


def main(argv: list[str] | None = None) -> int:
    from selfrevision.errors import ConfigError
    from selfrevision.sim.config import load_embodied_config
    from selfrevision.sim.scenes import scene_blocks

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or "=" in args[0]:
        print("usage: python -m selfrevision.sim.sandbox FILE [scene=NAME] [key=value ...]", file=sys.stderr)
        return 2
    path = Path(args.pop(0))
    scene_name = next((a.split("=", 1)[1] for a in args if a.startswith("scene=")), None)
    try:
        config = load_embodied_config([a for a in args if not a.startswith("scene=")])
        code = path.read_text()
    except (ConfigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    scenes = {s.name: s for s in config.scenes}
    if scene_name is not None and scene_name not in scenes:
        print(f"error: unknown scene {scene_name!r}; scenes: {', '.join(scenes)}", file=sys.stderr)
        return 2
    scene = scenes[scene_name] if scene_name else config.scenes[0]
    with BlockWorld(config.world) as world:
        world.reset(scene_blocks(scene, config.world))
        result = run_policy_code(code, world, config.sandbox)
    out = {"ok": result.ok, "error": result.error, "steps": [asdict(s) for s in result.steps],
           "final_positions": result.final_positions, "output": result.output, "scene": scene.name}
    print(json.dumps(out))
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
