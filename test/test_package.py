"""The ROS package around the code: launch/hsm.launch.py (read as source: launch and launch_ros
are not installed here), package.xml's dependencies against the imports, the licence, and what
setup.py installs."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path
from xml.etree import ElementTree

import pytest
import setuptools  # noqa: F401 -- first: it decides which distutils (its own or Python's) setup() runs on

from hsm_ros.serving.settings import SPECS
from hsm_ros.topics import INPUTS, LEFT_IMAGE, RIGHT_IMAGE, compressed

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "hsm.launch.py"
PACKAGE = "hsm_ros"

#: The launch file's interface, as its docstring documents it.
LAUNCH_ARGUMENTS = {
    "namespace", "params_file", "weights", "deadline_ms", "image_transport", "left_image", "right_image",
    "left_info", "right_info", "lifecycle", "point_cloud", "point_cloud_queue_size",
}
#: hsm_node's input topics (what a camera driver's topics are remapped onto), with the
#: image_transport compressed streams of the images: the launch file spells what hsm_ros.topics names.
NODE_INPUTS = {*INPUTS, compressed(LEFT_IMAGE), compressed(RIGHT_IMAGE)}

#: Top-level module -> the package.xml key that provides it.
MODULE_KEYS = {
    "rclpy": "rclpy",
    "rcl_interfaces": "rcl_interfaces",
    "rosgraph_msgs": "rosgraph_msgs",
    "geometry_msgs": "geometry_msgs",
    "builtin_interfaces": "builtin_interfaces",
    "std_msgs": "std_msgs",
    "sensor_msgs": "sensor_msgs",
    "stereo_msgs": "stereo_msgs",
    "diagnostic_msgs": "diagnostic_msgs",
    "lifecycle_msgs": "lifecycle_msgs",
    "launch": "launch",
    "launch_ros": "launch_ros",
    "numpy": "python3-numpy",
    "cv2": "python3-opencv",
    "torch": "python3-torch",
    "tqdm": "python3-tqdm",
    "matplotlib": "python3-matplotlib",
    "skimage": "python3-skimage",
    "yaml": "python3-yaml",
    "pytest": "python3-pytest",
    "setuptools": "python3-setuptools",
    "rosbags": "python3-rosbags-pip",
    # ruamel.yaml comes with rosbags (its YAML reader); the bag reader reads metadata.yaml with it.
    "ruamel": "python3-rosbags-pip",
    # rosdep has no key for mcap alone; mcap-ros2-support (pip) depends on it.
    "mcap": "mcap-ros2-support",
    "mcap_ros2": "mcap-ros2-support",
    "trimesh": "python3-trimesh",
    "onnxruntime": "python3-onnxruntime-pip",
    # protobuf comes with onnx; the stage graphs' reader names its decoding error.
    "google": "python3-protobuf",
}
#: Imports of optional features that rosdep has no key for: each must come with an extra of
#: setup.py (the distribution named here), and package.xml says so in a comment.
PIP_EXTRAS = {"onnx": "onnx", "onnxscript": "onnxscript", "ray": "ray", "openvino": "openvino",
              "foxglove": "foxglove-sdk"}
RUN_TAGS = ("exec_depend", "depend")
TEST_TAGS = ("test_depend", "exec_depend", "depend")


# --- helpers -----------------------------------------------------------------------------------

def _launch_tree() -> ast.Module:
    return ast.parse(LAUNCH_FILE.read_text(), filename=str(LAUNCH_FILE))


def _calls(tree: ast.AST, *names: str) -> list[ast.Call]:
    return [node for node in ast.walk(tree)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in names]


def _constant_argument(call: ast.Call, keyword: str | None = None) -> object:
    """The call's first positional argument (or the named keyword) when it is a literal."""
    if keyword is None:
        value = call.args[0] if call.args else None
    else:
        value = next((k.value for k in call.keywords if k.arg == keyword), None)
    return value.value if isinstance(value, ast.Constant) else None


def _resolve(tree: ast.AST, value: ast.expr) -> ast.expr:
    """A name bound once by plain assignment -> the expression it was bound to."""
    if isinstance(value, ast.Name):
        bound = [node.value for node in ast.walk(tree) if isinstance(node, ast.Assign)
                 and any(isinstance(target, ast.Name) and target.id == value.id for target in node.targets)]
        assert len(bound) == 1, f"{value.id} is assigned {len(bound)} times in {LAUNCH_FILE.name}"
        return bound[0]
    return value


def _node_actions(tree: ast.AST) -> list[dict]:
    """Each Node / LifecycleNode of the launch file: package, executable, parameter names, remapped topics."""
    actions = []
    for call in _calls(tree, "Node", "LifecycleNode"):
        keywords = {k.arg: k.value for k in call.keywords}
        parameters = _resolve(tree, keywords["parameters"]) if "parameters" in keywords else ast.List(elts=[])
        names = {key.value for element in getattr(parameters, "elts", [])
                 for dictionary in [_resolve(tree, element)] if isinstance(dictionary, ast.Dict)
                 for key in dictionary.keys if isinstance(key, ast.Constant)}
        remappings = _resolve(tree, keywords["remappings"]) if "remappings" in keywords else ast.List(elts=[])
        remapped = {pair.elts[0].value for pair in getattr(remappings, "elts", [])
                    if isinstance(pair, ast.Tuple) and isinstance(pair.elts[0], ast.Constant)}
        actions.append({"package": _constant_argument(call, "package"),
                        "executable": _constant_argument(call, "executable"),
                        "parameters": names, "remapped": remapped, "line": call.lineno})
    return actions


def _distribution(monkeypatch: pytest.MonkeyPatch):
    """setup.py run up to the point where its arguments are known (nothing is built)."""
    # After setuptools (imported above): the distutils that setup.py's setup() runs on.
    from distutils.core import run_setup

    monkeypatch.chdir(REPO)
    return run_setup(str(REPO / "setup.py"), stop_after="init")


def _installed(distribution, destination: str) -> set[str]:
    return {file for target, files in distribution.data_files if target == destination for file in files}


def _third_party_imports(root: Path, local: set[str]) -> dict[str, str]:
    """Top-level modules imported under ``root`` that are neither stdlib, hsm_ros nor in ``local``
    -> the first file importing each."""
    found: dict[str, str] = {}
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for module in modules:
                top = module.split(".")[0]
                if top in sys.stdlib_module_names or top == PACKAGE or top in local:
                    continue
                found.setdefault(top, str(path.relative_to(REPO)))
    return found


def _declared(*tags: str) -> set[str]:
    root = ElementTree.parse(REPO / "package.xml").getroot()
    return {element.text.strip() for tag in tags for element in root.findall(tag)}


# --- launch/hsm.launch.py ----------------------------------------------------------------------

def test_launch_file_defines_generate_launch_description():
    tree = _launch_tree()
    functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert "generate_launch_description" in functions, f"{LAUNCH_FILE} defines only {sorted(functions)}"


def test_launch_arguments_are_the_documented_set():
    tree = _launch_tree()
    declared = [_constant_argument(call) for call in _calls(tree, "DeclareLaunchArgument")]
    assert len(declared) == len(set(declared)), f"a launch argument is declared twice: {declared}"
    assert set(declared) == LAUNCH_ARGUMENTS, (
        f"undocumented: {sorted(set(declared) - LAUNCH_ARGUMENTS)}, "
        f"missing: {sorted(LAUNCH_ARGUMENTS - set(declared))}")
    docstring = ast.get_docstring(tree) or ""
    undocumented = sorted(name for name in declared if f"\n  {name} " not in docstring)
    assert not undocumented, f"launch arguments missing from the launch file's docstring: {undocumented}"
    used = {_constant_argument(call) for call in _calls(tree, "LaunchConfiguration")}
    assert used <= set(declared), f"LaunchConfiguration of undeclared arguments: {sorted(used - set(declared))}"


def test_launch_executables_are_installed_console_scripts(monkeypatch):
    scripts = {entry.split("=")[0].strip()
               for entry in _distribution(monkeypatch).entry_points["console_scripts"]}
    actions = [action for action in _node_actions(_launch_tree()) if action["package"] == PACKAGE]
    executables = {action["executable"] for action in actions}
    assert {"hsm_node", "hsm_lifecycle_node"} <= executables, f"the launch file starts {sorted(executables)}"
    assert executables <= scripts, (
        f"the launch file starts {sorted(executables - scripts)}, not console_scripts of setup.py "
        f"({sorted(scripts)})")


def test_launch_sets_only_node_parameters_and_remaps_node_inputs():
    actions = [action for action in _node_actions(_launch_tree()) if action["package"] == PACKAGE]
    for action in actions:
        unknown = sorted(action["parameters"] - set(SPECS))
        assert not unknown, (f"{action['executable']} (line {action['line']}) is given parameters that "
                             f"hsm_ros.serving.settings.PARAMETERS lacks: {unknown}")
        assert {"weights", "deadline_ms", "image_transport"} <= action["parameters"], action
        assert action["remapped"] == NODE_INPUTS, (
            f"{action['executable']} remaps {sorted(action['remapped'])}, the node's inputs are {sorted(NODE_INPUTS)}")


def test_launch_point_cloud_node_gets_a_queue_for_our_latency():
    tree = _launch_tree()
    [point_cloud] = [action for action in _node_actions(tree) if action["package"] == "stereo_image_proc"]
    assert point_cloud["executable"] == "point_cloud_node"
    assert "queue_size" in point_cloud["parameters"], "point_cloud_node keeps its queue of 5: no cloud at our latency"
    assert "left/image_rect_color" in point_cloud["remapped"], "point_cloud_node's left image is not ours"
    [queue] = [call for call in _calls(tree, "DeclareLaunchArgument")
               if _constant_argument(call) == "point_cloud_queue_size"]
    assert int(_constant_argument(queue, "default_value")) >= 15, "15 frames = 0.5 s at 30 Hz"


def test_launch_file_and_parameter_file_are_installed(monkeypatch):
    tree = _launch_tree()
    distribution = _distribution(monkeypatch)
    assert "launch/hsm.launch.py" in _installed(distribution, f"share/{PACKAGE}/launch"), (
        f"setup.py does not install launch/hsm.launch.py to share/{PACKAGE}/launch: {distribution.data_files}")
    # Every PathJoinSubstitution([FindPackageShare("hsm_ros"), ...]) names an installed source file.
    for call in _calls(tree, "PathJoinSubstitution"):
        first, *parts = call.args[0].elts
        assert isinstance(first, ast.Call) and _constant_argument(first) == PACKAGE, ast.unparse(call)
        *folders, name = [part.value for part in parts]
        source = "/".join([*folders, name])
        assert (REPO / source).is_file(), f"{ast.unparse(call)}: {source} is not in the source tree"
        destination = "/".join([f"share/{PACKAGE}", *folders])
        assert source in _installed(distribution, destination), f"setup.py does not install {source} to {destination}"


# --- package.xml, LICENSE ----------------------------------------------------------------------

@pytest.mark.parametrize(("root", "tags"), [("hsm_ros", RUN_TAGS), ("launch", RUN_TAGS), ("test", TEST_TAGS)])
def test_package_xml_declares_every_import(root, tags, monkeypatch):
    declared = _declared(*tags)
    # The tests import their helper modules (conftest, ros_harness) by top-level name.
    local = {path.stem for path in (REPO / root).glob("*.py")} if root == "test" else set()
    extras = {requirement for requirements in _distribution(monkeypatch).extras_require.values()
              for requirement in requirements}
    for module, first_file in _third_party_imports(REPO / root, local).items():
        if module in PIP_EXTRAS:
            assert any(requirement.startswith(PIP_EXTRAS[module]) for requirement in extras), (
                f"{first_file} imports {module}, which no extra of setup.py installs")
            assert f"pip: {PIP_EXTRAS[module]}" in (REPO / "package.xml").read_text(), (
                f"package.xml does not say that {PIP_EXTRAS[module]} comes from pip")
            continue
        assert module in MODULE_KEYS, (f"{first_file} imports {module}: add its rosdep key to MODULE_KEYS "
                                       f"in {Path(__file__).name} and to package.xml")
        assert MODULE_KEYS[module] in declared, (
            f"{first_file} imports {module}, but package.xml has no <{tags[0]}>{MODULE_KEYS[module]}</{tags[0]}>")


def test_package_xml_maintainer_and_licence(monkeypatch):
    root = ElementTree.parse(REPO / "package.xml").getroot()
    email = root.find("maintainer").get("email")
    local, _, domain = email.partition("@")
    assert local and "." in domain and " " not in email, f"maintainer e-mail {email!r}"
    assert domain.split(".")[-2:] not in (["example", "com"], ["example", "org"]) and domain != "localhost", (
        f"maintainer e-mail {email!r} is a placeholder")
    license_tag = root.find("license")
    assert (license_tag.text, license_tag.get("file")) == ("MIT", "LICENSE"), (
        f"package.xml: <license file={license_tag.get('file')!r}>{license_tag.text}</license>, "
        "expected <license file=\"LICENSE\">MIT</license>")
    text = (REPO / "LICENSE").read_text()
    assert text.splitlines()[0] == "MIT License", f"LICENSE starts {text.splitlines()[0]!r}"
    assert "Permission is hereby granted, free of charge" in text and "hsm_ros developers" in text
    distribution = _distribution(monkeypatch)
    assert "LICENSE" in _installed(distribution, f"share/{PACKAGE}"), "setup.py does not install LICENSE"
    assert distribution.metadata.license == license_tag.text, "setup.py's licence differs from package.xml's"


def test_the_package_says_it_is_typed(monkeypatch):
    """PEP 561: the py.typed marker ships with the package, so that users' type checkers read our hints."""
    distribution = _distribution(monkeypatch)
    assert (REPO / PACKAGE / "py.typed").is_file()
    assert "py.typed" in distribution.package_data[PACKAGE], distribution.package_data


# --- README ------------------------------------------------------------------------------------

README_MAX_LINES = 150


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces as dashes."""
    return "".join(character for character in heading.strip().lower().replace(" ", "-")
                   if character.isalnum() or character in "-_")


def test_the_readme_is_short_names_every_tool_and_links_to_what_exists(monkeypatch):
    """A newcomer's five minutes: at most README_MAX_LINES lines, every console script in its
    tools table, and every relative link (and #anchor) pointing at a file (and heading) that
    exists. Bugs caught: a new tool the README never names (hsm_view), a link to a renamed
    section, the README growing back into a manual."""
    readme = (REPO / "README.md").read_text()
    assert len(readme.splitlines()) <= README_MAX_LINES, f"README.md has {len(readme.splitlines())} lines"
    tools = {entry.split("=")[0].strip() for entry in _distribution(monkeypatch).entry_points["console_scripts"]}
    unnamed = sorted(tool for tool in tools if f"| `{tool}` |" not in readme)
    assert not unnamed, f"the README's tools table does not name {unnamed}"
    broken = []
    for target in re.findall(r"\]\(((?!https?:)[^)\s]+)\)", readme):
        path, _, anchor = target.partition("#")
        document = REPO / path
        if not document.exists():
            broken.append(target)
        elif anchor and anchor not in {_anchor(line.lstrip("#")) for line in document.read_text().splitlines()
                                       if line.startswith("#")}:
            broken.append(target)
    assert not broken, f"README links to what does not exist: {broken}"
