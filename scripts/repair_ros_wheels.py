"""Rewrite the wheel build container's paths in the venv's exported CMake files.

The ros-jazzy-* wheels ship CMake config files that hard-code the Python include directory and
numpy's include directory of the container they were built in (/opt/python/cp311-cp311/...).
rosidl's generate step then fails to find Python.h. This replaces those paths with this venv's
own, in place and idempotently (a second run finds nothing to change). See NOTES.md section 1.
"""
from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

import numpy

BAD_NUMPY = "/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include"
BAD_INCLUDE = "/opt/python/cp311-cp311/include/python3.11"


def main() -> int:
    venv = Path(sys.prefix)
    good_numpy = numpy.get_include()
    good_include = sysconfig.get_paths()["include"]
    changed = 0
    for path in sorted((venv / "share").glob("*/cmake/**/*.cmake")):
        text = path.read_text(errors="surrogateescape")
        if BAD_NUMPY not in text and BAD_INCLUDE not in text:
            continue
        new = text.replace(BAD_NUMPY, good_numpy).replace(BAD_INCLUDE, good_include)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(new, errors="surrogateescape")
        tmp.replace(path)
        changed += 1
    print(f"[setup] ROS wheel CMake files repaired: {changed} changed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
