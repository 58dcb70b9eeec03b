#!/usr/bin/env python3
"""Repoint the CMake export files of the ROS 2 PyPI wheels at this machine's Python.

The ``ros-jazzy-*`` wheels are built on a manylinux machine and their CMake export files
(``share/<pkg>/cmake/*.cmake``) hard-code that machine's Python include directory and numpy
include directory (``/opt/python/cp311-cp311/...``). Building an interface package against
them then fails with "includes non-existent path". This script rewrites those paths to the
running interpreter's include directory and numpy's, in place. It is idempotent: a second
run finds nothing to change and says so.

Usage: ``python fixup_wheel_cmake.py PREFIX`` where PREFIX is the virtual environment.
"""

import pathlib
import re
import sys
import sysconfig

import numpy

PYTHON_INCLUDE = re.compile(r'/opt/python/cp3\d+-cp3\d+/include/python3\.\d+')
NUMPY_INCLUDE = re.compile(
    r'/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages/numpy/_?core/include')


def fix_file(path: pathlib.Path, python_include: str, numpy_include: str) -> bool:
    """Rewrite one CMake file; return True when it changed."""
    text = path.read_text(encoding='utf-8')
    new = NUMPY_INCLUDE.sub(numpy_include, text)
    new = PYTHON_INCLUDE.sub(python_include, new)
    if new == text:
        return False
    tmp = path.with_suffix(path.suffix + '.tmp')
    tmp.write_text(new, encoding='utf-8')
    tmp.replace(path)
    return True


def main(argv: list[str]) -> int:
    """Fix every CMake export file under PREFIX/share."""
    if len(argv) != 2:
        print('usage: fixup_wheel_cmake.py PREFIX', file=sys.stderr)
        return 2
    share = pathlib.Path(argv[1]) / 'share'
    if not share.is_dir():
        print(f'fixup_wheel_cmake: no share/ folder under {argv[1]}', file=sys.stderr)
        return 1
    python_include = sysconfig.get_paths()['include']
    numpy_include = numpy.get_include()
    changed = [p for p in sorted(share.glob('*/cmake/*.cmake'))
               if fix_file(p, python_include, numpy_include)]
    print(f'fixup_wheel_cmake: {len(changed)} CMake files repointed to {python_include} '
          f'and {numpy_include}')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv))
