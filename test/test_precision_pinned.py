"""Every test that runs the matcher names its precision. Precision ``auto``, the default, is
bf16 on CPUs with native bf16 (AVX-512 BF16, AMX) and fp32 elsewhere, so a test that compares the
default's numbers with fp32 ones (exported stages, a stored reference, a tolerance measured on an
AVX2 CPU) passes on one kind of CPU and fails on another.

The rule, checked on the sources of test/ with ``ast`` (:func:`unpinned_calls`):

* a ``StereoMatcher(...)`` call passes ``precision=`` (``**options`` does not count);
* an invocation of a matcher tool (:data:`MATCHER_TOOLS`) passes ``--precision`` where the command
  it runs takes the option (by the tool's parser: hsm_bench's ``model`` only). An invocation is a
  call of the tool's ``main`` imported from ``hsm_ros.cli.<module>``; an argument list (a list or
  tuple literal) with an element naming the tool: its executable (``"hsm_disparity"``, a path
  ending in ``/hsm_disparity``, e.g. through a variable ``shutil.which`` set), ``"-m",
  "hsm_ros.cli.<module>"``, or Python code importing ``hsm_ros.cli.<module>``; and a call of a
  helper that passes a parameter of its own on into one whole (``_hsm_disparity(*arguments)``,
  ``main(argv)``), checked at each of its calls. ``--precision`` counts where the command line
  holds the literal ``"--precision"``, itself or in what a name in it was assigned (in the same
  function or at module level) or a module function it calls returns.

Exempt are calls inside ``with pytest.raises(...)``, which compare nothing, and calls marked with
:data:`MARKER` and why the precision does not matter there (``# precision: any (an error path)``:
the numbers compared, if any, are a shape, an exit status, a message, ...). The marker goes on a
line of the call or on a comment line right above it; on a test's ``def`` line (or above it) it
exempts the whole test, in a helper's call of the tool every call of the helper."""

from __future__ import annotations

import argparse
import ast
import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

#: The comment that exempts a call: its numbers do not depend on the precision.
MARKER = "# precision: any"
#: The tools that run the matcher, with their module in hsm_ros.cli.
MATCHER_TOOLS = {"hsm_disparity": "disparity", "hsm_eval": "evaluate", "hsm_process": "process",
                 "hsm_bench": "bench"}
TEST_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Offence:
    """A call at ``path``:``line`` that runs the matcher at the default precision: ``what`` says which."""

    path: str
    line: int
    what: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.what}"


def _takes_precision(parser: argparse.ArgumentParser) -> bool:
    """Whether ``parser`` has a ``--precision`` option (argparse lists its options in ``_actions`` only)."""
    return any("--precision" in action.option_strings for action in parser._actions)


@cache
def commands_taking_precision(tool: str) -> frozenset[str | None]:
    """The commands of ``tool`` with a ``--precision`` option, by its parser: None for the tool
    itself, a subcommand's name for that subcommand."""
    parser = importlib.import_module(f"hsm_ros.cli.{MATCHER_TOOLS[tool]}").build_parser()
    commands: set[str | None] = {None} if _takes_precision(parser) else set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            commands |= {name for name, command in action.choices.items() if _takes_precision(command)}
    return frozenset(commands)


def _tool_in_code(text: str) -> str | None:
    """The matcher tool whose module the Python code ``text`` imports, or None."""
    return next((tool for tool, module in MATCHER_TOOLS.items()
                 if re.search(rf"\b(from|import) hsm_ros\.cli\.{module}\b", text)), None)


def _tool_module(text: str) -> str | None:
    """The matcher tool ``text`` is the module of (``python -m`` runs it), or None."""
    return next((tool for tool, module in MATCHER_TOOLS.items() if text == f"hsm_ros.cli.{module}"), None)


def _tool_executable(text: str) -> str | None:
    """The matcher tool ``text`` is the executable of (its name or a path to it), or None."""
    return next((tool for tool in MATCHER_TOOLS if text == tool or text.endswith(f"/{tool}")), None)


class _Source:
    """One test file's syntax tree, with the questions the rule asks of it."""

    def __init__(self, source: str):
        self.lines, self.tree = source.splitlines(), ast.parse(source)
        self.parents = {child: node for node in ast.walk(self.tree) for child in ast.iter_child_nodes(node)}
        #: Local name -> tool, for ``from hsm_ros.cli.<module> import main [as name]``.
        self.mains = {alias.asname or alias.name: tool for node in ast.walk(self.tree)
                      if isinstance(node, ast.ImportFrom) and node.module
                      for tool, module in MATCHER_TOOLS.items() if node.module == f"hsm_ros.cli.{module}"
                      for alias in node.names if alias.name == "main"}
        #: Name -> the module's function of that name.
        self.functions = {node.name: node for node in self.tree.body if isinstance(node, ast.FunctionDef)}
        #: (scope, name) -> the values assigned to the name there.
        self.assignments: dict[tuple[ast.AST, str], list[ast.expr]] = {}
        for node in ast.walk(self.tree):
            if isinstance(node, ast.Assign | ast.AnnAssign) and node.value is not None:
                for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    if isinstance(target, ast.Name):
                        self.assignments.setdefault((self.scope(node), target.id), []).append(node.value)

    def scope(self, node: ast.AST) -> ast.AST:
        """The function ``node`` is in, else the module."""
        while node in self.parents:
            node = self.parents[node]
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                return node
        return self.tree

    def assigned(self, name: str, scope: ast.AST) -> list[ast.expr]:
        """The values assigned to ``name`` in ``scope`` and at module level."""
        return [*self.assignments.get((scope, name), []),
                *(self.assignments.get((self.tree, name), []) if scope is not self.tree else [])]

    def find(self, node: ast.AST, scope: ast.AST, pick: Callable[[str], str | None],
             seen: frozenset[str] = frozenset()) -> str | None:
        """The first non-None ``pick`` of a string literal in ``node``'s tree, in a value assigned
        to a name in it (in ``scope`` or at module level) or in what a module function it calls
        returns, followed through further names and calls."""
        for child in ast.walk(node):
            if isinstance(child, ast.Constant) and isinstance(child.value, str) and (picked := pick(child.value)):
                return picked
            if isinstance(child, ast.Name) and child.id not in seen:
                for value in self.assigned(child.id, scope):
                    if picked := self.find(value, scope, pick, seen | {child.id}):
                        return picked
            if (isinstance(child, ast.Call) and isinstance(child.func, ast.Name) and child.func.id not in seen
                    and (function := self.functions.get(child.func.id))):
                for returned in ast.walk(function):
                    if isinstance(returned, ast.Return) and returned.value is not None and (
                            picked := self.find(returned.value, function, pick, seen | {child.func.id})):
                        return picked
        return None

    def tool_of_list(self, elements: list[ast.expr], scope: ast.AST) -> tuple[str, int] | None:
        """The matcher tool an argument list runs and the index of the element naming it, or None."""
        for index, element in enumerate(elements):
            if isinstance(element, ast.List | ast.Tuple | ast.Set | ast.Dict):
                continue  # a list of command lines, not one
            following = elements[index + 1] if index + 1 < len(elements) else None
            if (isinstance(element, ast.Constant) and element.value == "-m" and isinstance(following, ast.Constant)
                    and (tool := _tool_module(following.value))):
                return tool, index + 1
            if tool := self.find(element, scope, _tool_executable) or self.find(element, scope, _tool_in_code):
                return tool, index
        return None

    def names_precision(self, arguments: list[ast.expr], scope: ast.AST) -> bool:
        """Whether ``arguments`` (a command line) hold ``--precision``."""
        def option(text: str) -> str | None:
            return text if text == "--precision" or text.startswith("--precision=") else None

        return any(self.find(argument, scope, option) for argument in arguments)

    def marked(self, first: int, last: int) -> bool:
        """Whether :data:`MARKER` is on lines ``first`` to ``last`` (1-based) or opens the comment
        line right above them."""
        above = self.lines[first - 2].strip() if first > 1 else ""
        return above.startswith(MARKER) or any(MARKER in line for line in self.lines[first - 1:last])

    def exempt(self, call: ast.expr) -> bool:
        """Whether ``call`` is marked with :data:`MARKER`, in a function whose ``def`` line is, or
        inside ``with pytest.raises(...)``."""
        if self.marked(call.lineno, call.end_lineno or call.lineno):
            return True
        node = call
        while node in self.parents:
            node = self.parents[node]
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and self.marked(node.lineno, node.lineno):
                return True
            if isinstance(node, ast.With) and any(
                    isinstance(item.context_expr, ast.Call) and ast.unparse(item.context_expr.func) == "pytest.raises"
                    for item in node.items):
                return True
        return False


def _takes_precision_here(tool: str, arguments: list[ast.expr]) -> bool:
    """Whether the command line ``arguments`` of ``tool`` runs a command with a ``--precision``
    option: the tool's own, or its subcommand's (the first argument), or one that cannot be read
    off a literal."""
    commands = commands_taking_precision(tool)
    first = next(iter(arguments), None)
    if isinstance(first, ast.List | ast.Tuple):  # main([...])
        first = next(iter(first.elts), None)
    return None in commands or not isinstance(first, ast.Constant) or first.value in commands


def _forwarded_name(argument: ast.expr) -> str | None:
    """The name an argument of an invocation passes on whole (``argv``, ``*arguments``), or None."""
    argument = argument.value if isinstance(argument, ast.Starred) else argument
    return argument.id if isinstance(argument, ast.Name) else None


def _command_arguments(function: ast.FunctionDef | ast.AsyncFunctionDef, names: set[str],
                       call: ast.Call) -> list[ast.expr]:
    """The arguments of ``call`` (a call of helper ``function``) that the helper passes on into a
    command line as its parameters ``names``."""
    parameters = [*function.args.posonlyargs, *function.args.args]
    chosen = [call.args[index] for index, parameter in enumerate(parameters)
              if parameter.arg in names and index < len(call.args)]
    chosen += [keyword.value for keyword in call.keywords if keyword.arg in names]
    if function.args.vararg is not None and function.args.vararg.arg in names:
        chosen += call.args[len(parameters):]
    return chosen


def _parameters(function: ast.AST) -> set[str]:
    if not isinstance(function, ast.FunctionDef | ast.AsyncFunctionDef):
        return set()
    arguments = function.args
    named = [*arguments.posonlyargs, *arguments.args, *arguments.kwonlyargs, arguments.vararg]
    return {argument.arg for argument in named if argument is not None}


def unpinned_calls(source: str, path: str) -> list[Offence]:
    """The calls in test source ``source`` (of file ``path``) that run the matcher without naming
    a precision and are not exempt, by the rule of this module's docstring, in line order."""
    found = _Source(source)
    offences: list[Offence] = []
    invocations: list[tuple[ast.expr, str, list[ast.expr]]] = []  # (node, tool, its command line)
    for node in ast.walk(found.tree):
        if isinstance(node, ast.Call) and ast.unparse(node.func).split(".")[-1] == "StereoMatcher":
            if not any(keyword.arg == "precision" for keyword in node.keywords) and not found.exempt(node):
                offences.append(Offence(path, node.lineno, "StereoMatcher(...) without precision="))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in found.mains:
            invocations.append((node, found.mains[node.func.id], node.args))
        elif isinstance(node, ast.List | ast.Tuple) and (named := found.tool_of_list(node.elts, found.scope(node))):
            invocations.append((node, named[0], node.elts[named[1] + 1:]))
    helpers: set[str] = set()  # the functions that pass parameters of theirs into a command line
    while invocations:
        node, tool, arguments = invocations.pop()
        scope = found.scope(node)
        forwarded = _parameters(scope) & {_forwarded_name(argument) for argument in arguments}
        calls = [call for call in ast.walk(found.tree) if isinstance(call, ast.Call) and isinstance(call.func, ast.Name)
                 and isinstance(scope, ast.FunctionDef | ast.AsyncFunctionDef) and call.func.id == scope.name]
        if forwarded and calls:  # a helper: checked at its calls, unless it is marked
            if scope.name not in helpers and not found.exempt(node):
                helpers.add(scope.name)
                invocations += [(call, tool, _command_arguments(scope, forwarded, call)) for call in calls]
        elif (_takes_precision_here(tool, arguments) and not found.names_precision(arguments, scope)
              and not found.exempt(node)):
            offences.append(Offence(path, node.lineno, f"{tool} without --precision"))
    return sorted(offences, key=lambda offence: offence.line)


#: Runs of the matcher of each kind the rule knows, pinned, unpinned (the lines ending "# flagged")
#: and exempt.
EXAMPLE = """\
import shutil, subprocess, sys
from hsm_ros.cli.bench import main as hsm_bench
from hsm_ros.cli.disparity import main
from hsm_ros.inference.matcher import StereoMatcher

COMMON = ["left.png", "right.png", "--precision", "fp32"]

def _eval(*arguments):
    return subprocess.run([shutil.which("hsm_eval"), *arguments])

def _fails(argv):
    assert main(argv) == 1  # precision: any (error paths)

def test_runs(options):
    StereoMatcher(max_disparity=128)  # flagged
    StereoMatcher(max_disparity=128, **options)  # flagged
    StereoMatcher(max_disparity=128, precision="fp32")
    StereoMatcher()  # precision: any (the metadata)
    with pytest.raises(ValueError):
        StereoMatcher(scale=3)
    main(["left.png", "right.png"])  # flagged
    main([*COMMON, "--out", "run"])
    executable = shutil.which("hsm_disparity")
    subprocess.run([executable, "left.png", "right.png"])  # flagged
    subprocess.run([sys.executable, "-m", "hsm_ros.cli.process", "bag"])  # flagged
    subprocess.run([sys.executable, "-c", "from hsm_ros.cli.process import main; main()", "bag", "--precision=fp32"])
    _eval("bag")  # flagged
    _eval("bag", "--precision", "auto")
    _fails(["absent.png", "right.png"])
    hsm_bench(["model", "--sizes", "192x128"])  # flagged
    hsm_bench(["accuracy", "--search-ranges", "128"])  # no --precision to give
    subprocess.run(["hsm_replay", "bag"])  # not a matcher tool
"""


def test_the_rule_flags_every_kind_of_unpinned_run_and_nothing_else():
    flagged = [number for number, line in enumerate(EXAMPLE.splitlines(), 1) if line.endswith("# flagged")]
    offences = unpinned_calls(EXAMPLE, "example.py")
    assert [offence.line for offence in offences] == flagged, "\n".join(map(str, offences))
    assert str(offences[0]) == f"example.py:{flagged[0]}: StereoMatcher(...) without precision="
    assert str(offences[-1]) == f"example.py:{flagged[-1]}: hsm_bench without --precision"


def test_every_run_of_the_matcher_in_the_tests_names_its_precision():
    offences = [offence for path in sorted(TEST_DIR.glob("*.py"))
                for offence in unpinned_calls(path.read_text(), str(path.relative_to(TEST_DIR.parent)))]
    assert not offences, "runs at the default precision (auto: bf16 on some CPUs, fp32 on others):\n" + "\n".join(
        map(str, offences))
