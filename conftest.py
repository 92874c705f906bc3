"""Make the ROS-free package modules importable for plain pytest runs from the source tree.

After `colcon build` the same modules are also on PYTHONPATH through install/setup.bash;
the source tree comes first so that tests always exercise the checked-out code.
"""

import sys
from pathlib import Path

_SRC = Path(__file__).resolve().parent / "src"
for _pkg in sorted(_SRC.iterdir()):
    if (_pkg / _pkg.name).is_dir() and str(_pkg) not in sys.path:
        sys.path.insert(0, str(_pkg))

# Shared helpers of the system tests (test/rosutil.py) are importable from every test.
_TEST = Path(__file__).resolve().parent / "test"
if str(_TEST) not in sys.path:
    sys.path.insert(0, str(_TEST))
