"""Rewrite the build host's paths inside the ROS 2 wheels' exported CMake files.

The ROS 2 Jazzy wheels export CMake targets that name the wheel build host's Python include
directory and numpy include directory (/opt/python/cp311-cp311/...). CMake refuses an
imported target with a non-existent include path, so colcon cannot build exo_msgs. This
script rewrites those two paths to this interpreter's own, inside the venv only (nothing
outside the project is touched). It is idempotent: a second run changes nothing.

Usage: python tools/fix_ros_wheels_cmake.py [PREFIX]   (default: sys.prefix, the venv)
"""

import sys
import sysconfig
from pathlib import Path

import numpy

BUILD_HOST = "/opt/python/cp311-cp311"
REPLACEMENTS = {
    BUILD_HOST + "/lib/python3.11/site-packages/numpy/_core/include": numpy.get_include(),
    BUILD_HOST + "/include/python3.11": sysconfig.get_paths()["include"],
}


def main(argv: list) -> int:
    prefix = Path(argv[1]) if len(argv) > 1 else Path(sys.prefix)
    changed = 0
    for path in (prefix / "share").glob("*/cmake/*.cmake"):
        text = path.read_text(encoding="utf-8", errors="surrogateescape")
        if BUILD_HOST not in text:
            continue
        new = text
        for old, replacement in REPLACEMENTS.items():
            new = new.replace(old, replacement)
        if new != text:
            path.write_text(new, encoding="utf-8", errors="surrogateescape")
            changed += 1
    print(f"fix_ros_wheels_cmake: {changed} CMake file(s) rewritten under {prefix}/share")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
