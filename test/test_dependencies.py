"""Every import of the workspace's Python code is a declared, resolvable, pinned dependency.

Each .py file is parsed with `ast` (every `import` and `from ... import`, at any depth, so
also the lazy imports inside functions); the top-level module name is what counts. Relative
imports, the standard library (`sys.stdlib_module_names`), the workspace's own packages and
its local test helpers (rosutil, conftest, the peers, ...) are not dependencies. The others
are mapped to a rosdep key by the one table IMPORTS below, and:

(a) package.xml declares the key in the role the importing file has:
    - the package's own code (src/<pkg>/<pkg>/**, src/<pkg>/launch/**): depend or exec_depend;
    - its tests (src/<pkg>/test/**, and src/<pkg>/test_vectors/** that generates their
      vectors): depend, exec_depend or test_depend;
    - its setup.py, run by colcon to build it: depend, build_depend or buildtool_depend.
    The workspace-level tests (test/**, test/peers/**) are not part of any package: they
    drive the whole stack through exo_bringup (the `exo` command, the launch file), which
    exec-depends on every other package, and tools/run_tests.sh runs them. Their imports
    count as tests of exo_bringup. So do the pytest plugins that tools/run_tests.sh needs
    without any import (RUNNER_PLUGINS).
    An import with no rosdep key (rosdistro has none for it) cannot be declared without
    breaking `rosdep install`; package.xml names its pip distribution in a comment instead:
    `<!-- exec_depend without a rosdep key (...): NAME NAME -->` (or test_depend).
(b) every pip distribution behind those imports is a direct requirement in
    requirements/base.txt and pinned (NAME==VERSION) in requirements/constraints.txt, which
    is what `make setup` installs (setuptools excepted: it comes with the venv's interpreter,
    and pip freeze never lists it).
(c) every key that any package.xml declares is one rosdep knows: ROSDEP_KEYS records, for
    each key relied on, where rosdistro defines it. A key whose apt version is too old for
    the code (APT_TOO_OLD) carries version_gte in package.xml and is met by the pip pin; a
    key with no rule for Ubuntu noble (NO_NOBLE_RULE) is skipped by the README's rosdep
    command and comes from pip.

ROS-free and fast: it reads files only.
"""

from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "src"
WORKSPACE_PACKAGES = sorted(p.parent.name for p in SRC.glob("*/package.xml"))
# The package whose tests the workspace-level test/ folder counts as (see the docstring).
WORKSPACE_TESTS_OWNER = "exo_bringup"

# import name -> (rosdep key, pip distribution). A ROS package is its own key and comes from
# ROS (the wheels or /opt/ros/jazzy), not from requirements/base.txt. Key None: rosdistro
# has no key for it; pip only.
IMPORTS = {
    # ROS 2 Jazzy packages
    "action_msgs": ("action_msgs", None),
    "ament_index_python": ("ament_index_python", None),
    "builtin_interfaces": ("builtin_interfaces", None),
    "diagnostic_msgs": ("diagnostic_msgs", None),
    "launch": ("launch", None),
    "launch_ros": ("launch_ros", None),
    "rcl_interfaces": ("rcl_interfaces", None),
    "lifecycle_msgs": ("lifecycle_msgs", None),
    "rclpy": ("rclpy", None),
    "rosgraph_msgs": ("rosgraph_msgs", None),
    "sensor_msgs": ("sensor_msgs", None),
    "std_msgs": ("std_msgs", None),
    "std_srvs": ("std_srvs", None),
    "trajectory_msgs": ("trajectory_msgs", None),
    # Python packages with a rosdep key
    "hypothesis": ("python3-hypothesis", "hypothesis"),
    "matplotlib": ("python3-matplotlib", "matplotlib"),
    "numba": ("python3-numba", "numba"),
    "numpy": ("python3-numpy", "numpy"),
    "pytest": ("python3-pytest", "pytest"),
    "scipy": ("python3-scipy", "scipy"),
    "serial": ("python3-serial", "pyserial"),
    "setuptools": ("python3-setuptools", "setuptools"),
    "websockets": ("python3-websockets", "websockets"),
    "yaml": ("python3-yaml", "pyyaml"),
    # Python packages rosdistro has no key for
    "lz4": (None, "lz4"),
    "mcap": (None, "mcap"),
    "mcap_ros2": (None, "mcap-ros2-support"),
    "mujoco": (None, "mujoco"),
    "playwright": (None, "playwright"),
    "rosbags": (None, "rosbags"),
    "zstandard": (None, "zstandard"),
}

# pytest plugins that tools/run_tests.sh needs without an import: key -> (pip distribution,
# the text of tools/run_tests.sh that needs it).
RUNNER_PLUGINS = {
    "python3-pytest-timeout": ("pytest-timeout", "--timeout="),
}

# Every rosdep key the package.xml files rely on, and where rosdistro defines it (checked in
# the ros/rosdistro repository: rosdep/python.yaml for the Python keys, with rules for
# Debian and Ubuntu; jazzy/distribution.yaml, whose release platforms are Ubuntu noble and
# Debian bookworm, for the ROS packages, with the repository that releases them).
ROSDEP_KEYS = {
    "python3-hypothesis": "rosdistro rosdep/python.yaml",
    "python3-matplotlib": "rosdistro rosdep/python.yaml",
    "python3-numba": "rosdistro rosdep/python.yaml",
    "python3-numpy": "rosdistro rosdep/python.yaml",
    "python3-pytest": "rosdistro rosdep/python.yaml",
    "python3-pytest-timeout": "rosdistro rosdep/python.yaml",
    "python3-scipy": "rosdistro rosdep/python.yaml",
    "python3-serial": "rosdistro rosdep/python.yaml",
    "python3-setuptools": "rosdistro rosdep/python.yaml",
    "python3-websockets": "rosdistro rosdep/python.yaml",
    "python3-yaml": "rosdistro rosdep/python.yaml",
    "action_msgs": "rosdistro jazzy/distribution.yaml (rcl_interfaces)",
    "ament_cmake": "rosdistro jazzy/distribution.yaml (ament_cmake)",
    "ament_index_python": "rosdistro jazzy/distribution.yaml (ament_index)",
    "builtin_interfaces": "rosdistro jazzy/distribution.yaml (rcl_interfaces)",
    "diagnostic_msgs": "rosdistro jazzy/distribution.yaml (common_interfaces)",
    "launch": "rosdistro jazzy/distribution.yaml (launch)",
    "launch_ros": "rosdistro jazzy/distribution.yaml (launch_ros)",
    "rcl_interfaces": "rosdistro jazzy/distribution.yaml (rcl_interfaces)",
    "lifecycle_msgs": "rosdistro jazzy/distribution.yaml (rcl_interfaces)",
    "rclpy": "rosdistro jazzy/distribution.yaml (rclpy)",
    "rosgraph_msgs": "rosdistro jazzy/distribution.yaml (rcl_interfaces)",
    "rosidl_default_generators": "rosdistro jazzy/distribution.yaml (rosidl_defaults)",
    "rosidl_default_runtime": "rosdistro jazzy/distribution.yaml (rosidl_defaults)",
    "sensor_msgs": "rosdistro jazzy/distribution.yaml (common_interfaces)",
    "std_msgs": "rosdistro jazzy/distribution.yaml (common_interfaces)",
    "std_srvs": "rosdistro jazzy/distribution.yaml (common_interfaces)",
    "trajectory_msgs": "rosdistro jazzy/distribution.yaml (common_interfaces)",
}

# Keys rosdep resolves to an apt package too old for the code: key -> (the version the code
# needs, why). rosdistro has no pip key for websockets, so the pin in requirements/ supplies it.
APT_TOO_OLD = {
    "python3-websockets": (
        "13.0",
        "console_node serves with websockets.asyncio.server, new in websockets 13.0; Debian "
        "bookworm ships 10.4, and Ubuntu noble was released before 13.0",
    ),
}

# Keys whose rosdistro rule has no entry for Ubuntu noble (Jazzy's Tier 1 platform): rosdep
# stops there, so the README's rosdep command skips them and pip supplies them.
NO_NOBLE_RULE = {
    "python3-numba": "rosdistro's rule for Ubuntu names bionic and focal only",
}

# Dependency tags that satisfy an import, by the role of the importing file.
ALLOWED_TAGS = {
    "code": {"depend", "exec_depend"},
    "test": {"depend", "exec_depend", "test_depend"},
    "build": {"depend", "build_depend", "buildtool_depend"},
}
# Pip distributions that requirements/ does not pin, and why.
NOT_PINNED = {"setuptools": "part of the venv's interpreter (pip freeze never lists it)"}
PIP_COMMENT = re.compile(r"^\s*(exec_depend|test_depend) without a rosdep key \([^)]*\):(.*)$", re.S)


def normalized(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def source_files() -> dict:
    """(package, role) -> the .py files that count for it."""
    files = defaultdict(list)
    for package in WORKSPACE_PACKAGES:
        base = SRC / package
        for path in sorted(base.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            top = path.relative_to(base).parts[0]
            if path == base / "setup.py":
                role = "build"
            elif top in ("test", "test_vectors"):
                role = "test"
            else:
                role = "code"
            files[(package, role)].append(path)
    for path in sorted((ROOT / "test").rglob("*.py")):
        if "__pycache__" not in path.parts:
            files[(WORKSPACE_TESTS_OWNER, "test")].append(path)
    return files


FILES = source_files()
# Modules that are the workspace's own: its packages and the helper modules of test folders.
LOCAL_MODULES = set(WORKSPACE_PACKAGES) | {"conftest"}
for (_package, _role), _paths in FILES.items():
    if _role == "test":
        LOCAL_MODULES.update(p.stem for p in _paths)


def top_level_imports(path: Path) -> set:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.partition(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.partition(".")[0])
    return names


def external_imports() -> dict:
    """(package, role) -> {import name: [files importing it]}, third-party only."""
    found = defaultdict(lambda: defaultdict(list))
    for (package, role), paths in FILES.items():
        for path in paths:
            for name in top_level_imports(path):
                if name in sys.stdlib_module_names or name in LOCAL_MODULES:
                    continue
                found[(package, role)][name].append(path.relative_to(ROOT).as_posix())
    return found


IMPORTED = external_imports()


def package_xml(package: str) -> ET.Element:
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
    return ET.parse(SRC / package / "package.xml", parser=parser).getroot()


def declared(package: str) -> dict:
    """key -> the set of dependency tags package.xml declares it with."""
    tags = defaultdict(set)
    for element in package_xml(package):
        if isinstance(element.tag, str) and element.tag.endswith("depend"):
            tags[element.text.strip()].add(element.tag)
    return tags


def pip_comments(package: str) -> dict:
    """'exec_depend'/'test_depend' -> the pip distributions named in package.xml's comments."""
    named = defaultdict(set)
    for element in package_xml(package):
        if element.tag is ET.Comment:
            match = PIP_COMMENT.match(element.text)
            if match:
                named[match.group(1)].update(match.group(2).split())
    return named


def requirement_names(path: Path) -> set:
    names = set()
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.add(normalized(re.split(r"[\[<>=!~; ]", line, maxsplit=1)[0]))
    return names


def pins(path: Path) -> dict:
    pinned = {}
    for line in path.read_text().splitlines():
        name, sep, version = line.split("#", 1)[0].strip().partition("==")
        if sep:
            pinned[normalized(name)] = version.strip()
    return pinned


def version_tuple(version: str) -> tuple:
    return tuple(int(part) for part in re.findall(r"\d+", version)[:3])


def test_every_import_is_in_the_table():
    unknown = {
        name: files[0] for imports in IMPORTED.values() for name, files in imports.items() if name not in IMPORTS
    }
    assert not unknown, f"imports without a rosdep mapping in IMPORTS (name: first file): {unknown}"
    used = {name for imports in IMPORTED.values() for name in imports}
    assert set(IMPORTS) <= used, f"IMPORTS maps modules nothing imports: {sorted(set(IMPORTS) - used)}"


def test_local_modules_do_not_hide_dependencies():
    assert not LOCAL_MODULES & set(IMPORTS), "a local module has the name of a dependency"


@pytest.mark.parametrize("package", WORKSPACE_PACKAGES)
def test_package_xml_declares_every_import(package):
    tags = declared(package)
    comments = pip_comments(package)
    missing, undeclared_pip, needed_pip = [], [], defaultdict(set)
    for role in ("code", "test", "build"):
        for name, files in sorted(IMPORTED.get((package, role), {}).items()):
            if name not in IMPORTS:
                continue  # test_every_import_is_in_the_table says which
            key, dist = IMPORTS[name]
            if key is None:
                needed_pip["exec_depend" if role == "code" else "test_depend"].add(dist)
                pip_named = comments["exec_depend"] | (comments["test_depend"] if role == "test" else set())
                if dist not in pip_named:
                    undeclared_pip.append(f"{dist} ({role}, {files[0]})")
            elif not tags[key] & ALLOWED_TAGS[role]:
                missing.append(f"{key} as {'/'.join(sorted(ALLOWED_TAGS[role]))} (imported by {files[0]})")
    if package == WORKSPACE_TESTS_OWNER:
        for key in RUNNER_PLUGINS:
            if not tags[key] & ALLOWED_TAGS["test"]:
                missing.append(f"{key} as test_depend (tools/run_tests.sh)")
    assert not missing, f"{package}/package.xml lacks: {missing}"
    assert not undeclared_pip, f"{package}/package.xml names no pip-only dependency for: {undeclared_pip}"
    # A pip-only name that tests need only, or that nothing needs, is in the wrong comment.
    needed_pip["test_depend"] -= needed_pip["exec_depend"]
    for tag in ("exec_depend", "test_depend"):
        assert comments[tag] == needed_pip[tag], (
            f"{package}/package.xml's '{tag} without a rosdep key' comment should name "
            f"{sorted(needed_pip[tag])}, not {sorted(comments[tag])}"
        )


def test_every_declared_key_is_one_rosdep_knows():
    keys = {key for package in WORKSPACE_PACKAGES for key in declared(package)}
    keys |= {key for key, _dist in IMPORTS.values() if key} | set(RUNNER_PLUGINS)
    unknown = keys - set(ROSDEP_KEYS) - set(WORKSPACE_PACKAGES)
    assert not unknown, f"keys not confirmed in rosdistro (add to ROSDEP_KEYS with where): {sorted(unknown)}"
    assert set(ROSDEP_KEYS) <= keys, f"ROSDEP_KEYS lists keys nothing relies on: {sorted(set(ROSDEP_KEYS) - keys)}"
    assert set(APT_TOO_OLD) | set(NO_NOBLE_RULE) <= set(ROSDEP_KEYS)


def test_pip_distributions_are_required_and_pinned():
    requirements = requirement_names(ROOT / "requirements" / "base.txt")
    pinned = pins(ROOT / "requirements" / "constraints.txt")
    needed = {IMPORTS.get(name, (None, None))[1] for imports in IMPORTED.values() for name in imports} - {None}
    needed |= {dist for dist, _evidence in RUNNER_PLUGINS.values()}
    needed -= set(NOT_PINNED)
    assert not {normalized(d) for d in needed} - requirements, (
        f"imported but not in requirements/base.txt: {sorted(d for d in needed if normalized(d) not in requirements)}"
    )
    assert not {normalized(d) for d in needed} - set(pinned), (
        f"not pinned (==) in requirements/constraints.txt: {sorted(d for d in needed if normalized(d) not in pinned)}"
    )


def test_runner_plugins_are_what_the_test_runner_uses():
    runner = (ROOT / "tools" / "run_tests.sh").read_text()
    for key, (_dist, evidence) in RUNNER_PLUGINS.items():
        assert evidence in runner, f"tools/run_tests.sh no longer uses {key} ({evidence!r}): drop it"


@pytest.mark.parametrize("key", sorted(APT_TOO_OLD))
def test_keys_whose_apt_version_is_too_old_state_the_version(key):
    floor, _why = APT_TOO_OLD[key]
    dist = next(dist for k, dist in IMPORTS.values() if k == key)
    assert version_tuple(pins(ROOT / "requirements" / "constraints.txt")[normalized(dist)]) >= version_tuple(floor)
    declaring = [p for p in WORKSPACE_PACKAGES if key in declared(p)]
    assert declaring
    for package in declaring:
        for element in package_xml(package):
            if isinstance(element.tag, str) and element.tag.endswith("depend") and element.text.strip() == key:
                assert element.get("version_gte") == floor, f"{package}: {key} needs version_gte={floor!r}"


def test_readme_rosdep_command_skips_exactly_the_keys_noble_has_no_rule_for():
    readme = (ROOT / "README.md").read_text()
    commands = [line.strip() for line in readme.splitlines() if re.match(r"( {4}|\t)\s*rosdep install ", line)]
    assert commands, "README gives no rosdep install command"
    for command in commands:
        assert "--from-paths src --ignore-src" in command
        skipped = re.search(r"--skip-keys\s+(\"[^\"]*\"|\S+)", command)
        keys = set(skipped.group(1).strip('"').split()) if skipped else set()
        assert keys == set(NO_NOBLE_RULE), f"README's rosdep command skips {sorted(keys)}"
