from pathlib import Path

from setuptools import Extension, find_packages, setup

package_name = "exo_hw_bridge"
here = Path(__file__).resolve().parent
#: The firmware's core, from the sources of the Cortex-M3 build (firmware/core), plus its
#: host-only access functions (firmware/host): the emulated device runs this library
#: through ctypes (exo_hw_bridge.firmware_core). The package is built from the repository.
FIRMWARE = here.parent.parent / "firmware"
firmware_core = Extension(
    "exo_hw_bridge._exocore",
    sources=[
        str(FIRMWARE / "core" / "exo_protocol.c"),
        str(FIRMWARE / "core" / "exo_core.c"),
        str(FIRMWARE / "host" / "exo_host.c"),
    ],
    include_dirs=[str(FIRMWARE / "core"), str(FIRMWARE / "host")],
    extra_compile_args=["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-Wsign-conversion"],
    py_limited_api=False,
)


def share_files(*folders):
    """Every file under the given folders, installed to share/<package>/<folder>/..."""
    out = []
    for folder in folders:
        for path in sorted((here / folder).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts:
                rel = path.relative_to(here)
                out.append((str(Path("share", package_name, rel.parent)), [str(rel)]))
    return out


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        *share_files("config", "doc", "test_vectors"),
    ],
    ext_modules=[firmware_core],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="Exoskeleton stack maintainers",
    maintainer_email="exo-maintainers@example.org",
    description=(here / "package.xml").read_text().split("<description>")[1].split("</description>")[0],
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "serial_bridge = exo_hw_bridge.bridge_node:main",
            "emulated_device = exo_hw_bridge.emulated_device:main",
        ],
    },
)
