"""The colcon workspace is what a full ROS 2 install expects: packages in the ament index,
console scripts where `ros2 run` looks, package.xml format 3 with its dependencies."""

from __future__ import annotations

import ast
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ["exo_msgs", "exo_planning", "exo_control", "exo_sim", "exo_hw_bridge", "exo_bringup"]
PYTHON_PACKAGES = PACKAGES[1:]


def console_scripts(package: str) -> list:
    """(name, module:function) pairs declared in the package's setup.py."""
    tree = ast.parse((ROOT / "src" / package / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    return [tuple(part.strip() for part in e.value.split("=")) for e in value.elts]
    return []


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_is_format_3_with_real_dependencies(package):
    root = ET.parse(ROOT / "src" / package / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == package
    build_type = root.find("export/build_type").text
    assert build_type == ("ament_cmake" if package == "exo_msgs" else "ament_python")
    depends = {e.text for e in root if e.tag.endswith("depend")}
    if package != "exo_msgs":
        assert "rclpy" in depends and "exo_msgs" in depends
        imports = set()
        for path in (ROOT / "src" / package / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module:
                    imports.add(node.module.split(".")[0])
                elif isinstance(node, ast.Import):
                    imports.update(a.name.split(".")[0] for a in node.names)
        ros_imports = {m for m in imports if m.endswith("_msgs") or m.endswith("_srvs") or m.startswith("exo_")}
        ros_imports.discard(package)
        assert ros_imports <= depends, (
            f"{package} imports {sorted(ros_imports - depends)} without a package.xml dependency"
        )


@pytest.mark.parametrize("package", PACKAGES)
def test_package_is_in_the_ament_index(package):
    prefix = ROOT / "install" / package
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / package).is_file()
    prefixes = os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    assert str(prefix) in prefixes, "install/setup.bash was not sourced"
    from ament_index_python.packages import get_package_prefix

    assert Path(get_package_prefix(package)) == prefix


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_console_scripts_are_installed_where_ros2_run_looks(package):
    scripts = console_scripts(package)
    for name, target in scripts:
        exe = ROOT / "install" / package / "lib" / package / name
        assert exe.is_file() and os.access(exe, os.X_OK), f"{package}: {name} not installed at {exe}"
        module, _, function = target.partition(":")
        source = ROOT / "src" / package / (module.replace(".", "/") + ".py")
        assert source.is_file(), f"{name} points at missing module {module}"
        assert f"def {function}(" in source.read_text(), f"{name}: {module} has no {function}()"
    assert (ROOT / "src" / package / "resource" / package).is_file()
