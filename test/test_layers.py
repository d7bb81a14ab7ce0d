"""The house's layering and room sizes, read from the source with ``ast``: the offline layers import
nothing of the ROS edge (lazy imports inside functions included), and no module or function grows
past what a reader takes in at once."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "hsm_ros"
#: Modules and packages (dotted, under hsm_ros) that must run without a ROS installation.
OFFLINE = ("model", "inference", "lazy", "export", "choices", "sizes", "openmp", "anytime", "datasets",
           "evaluation", "training", "messages", "processing", "regions", "serving", "topics", "viewer")
#: What an offline module must not import: the ROS edge, the tools, rclpy and ROS message packages.
FORBIDDEN = ("hsm_ros.ros", "hsm_ros.cli", "rclpy", "builtin_interfaces", "diagnostic_msgs", "geometry_msgs",
             "lifecycle_msgs", "rcl_interfaces", "rosgraph_msgs", "sensor_msgs", "std_msgs", "stereo_msgs")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60
#: Functions that are declarative tables, allowed past the limit: argparse's ``build_parser`` is one
#: ``add_argument`` per option, and splitting it would scatter a tool's interface.
TABLES = ("build_parser",)


def _modules() -> dict[str, Path]:
    """Dotted name (``hsm_ros.x.y``) -> file, for every module of the package."""
    modules = {}
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imported_modules(name: str, path: Path) -> set[str]:
    """Every module ``path`` (module ``name``) imports anywhere in its body, relative imports
    resolved: ``from .x import y`` gives ``pkg.x`` and ``pkg.x.y``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _is_offline(name: str) -> bool:
    relative = name.removeprefix("hsm_ros.")
    return any(relative == layer or relative.startswith(f"{layer}.") for layer in OFFLINE)


def _forbidden(module: str) -> bool:
    return any(module == banned or module.startswith(f"{banned}.") for banned in FORBIDDEN)


def test_the_layer_lists_name_real_modules():
    """Every offline layer named exists, so a renamed package cannot silently leave the check."""
    names = {name.removeprefix("hsm_ros.") for name in _modules()}
    assert not [layer for layer in OFFLINE if layer not in names], f"no module for {set(OFFLINE) - names}"


def test_imports_resolve_relative_and_lazy_ones(tmp_path):
    """The import reader sees relative imports (resolved against the package) and imports inside functions."""
    module = tmp_path / "evaluate.py"
    module.write_text("from ..ros.convert import x\n\ndef f():\n    import rclpy\n    from . import frame\n")
    assert imported_modules("hsm_ros.datasets.evaluate", module) >= {
        "hsm_ros.ros.convert", "hsm_ros.ros.convert.x", "rclpy", "hsm_ros.datasets", "hsm_ros.datasets.frame"}


def test_offline_layers_import_nothing_of_ros():
    """No module of an offline layer imports hsm_ros.ros, hsm_ros.cli, rclpy or a ROS
    message package, at its top or inside a function."""
    offenders = {name: sorted(module for module in imported_modules(name, path) if _forbidden(module))
                 for name, path in _modules().items() if _is_offline(name)}
    assert not {name: bad for name, bad in offenders.items() if bad}


def test_no_module_is_over_500_lines():
    """Every module has at most 500 lines."""
    long = {str(path.relative_to(PACKAGE_DIR.parent)): count for path in _modules().values()
            if (count := len(path.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def _long_functions(path: Path) -> dict[str, int]:
    """``file:line name`` -> lines of every function over the limit that is not a table."""
    found = {}
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name not in TABLES:
            lines = node.end_lineno - node.lineno + 1
            if lines > MAX_FUNCTION_LINES:
                found[f"{path.relative_to(PACKAGE_DIR.parent)}:{node.lineno} {node.name}"] = lines
    return found


@pytest.mark.parametrize("path", sorted(_modules().values()), ids=lambda path: str(path.relative_to(PACKAGE_DIR)))
def test_no_function_is_over_60_lines(path):
    """Every function (decorators excluded, docstring included) has at most 60 lines, argparse
    ``build_parser`` tables excepted."""
    assert not _long_functions(path), f"functions over {MAX_FUNCTION_LINES} lines: {_long_functions(path)}"
