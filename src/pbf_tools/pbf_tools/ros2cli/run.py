# SPDX-License-Identifier: Apache-2.0
"""``ros2 run PKG EXE [args]``: find an executable in the ament index and exec it."""

import argparse
import os
from typing import Any, List

from pbf_tools.ros2cli.common import CliError, list_packages, package_prefix


def add_parser(commands: Any) -> None:
    """Add the ``run`` command to the ``ros2`` parser.

    Parameters
    ----------
    commands : argparse._SubParsersAction
        The ``ros2`` sub-parsers.
    """
    p = commands.add_parser(
        'run', help='Run a package specific executable',
        description='Run a package specific executable (ament index lookup over '
                    'AMENT_PREFIX_PATH; arguments, --ros-args included, are passed on).')
    p.add_argument('--prefix', help='Prefix command, which should go before the executable '
                                    "(e.g. 'gdb -ex run --args'); split on whitespace")
    p.add_argument('package_name', help='Name of the ROS package')
    p.add_argument('executable_name', help='Name of the executable')
    p.add_argument('argv', nargs=argparse.REMAINDER,
                   help='Pass arbitrary arguments to the executable')
    p.set_defaults(func=main, _parser=p)


def find_executable(package: str, executable: str) -> str:
    """Return the path of ``PREFIX/lib/PKG/EXE`` for an ament package.

    Parameters
    ----------
    package : str
        Package name.
    executable : str
        Executable name.

    Returns
    -------
    str
        Absolute path of an executable file.

    Raises
    ------
    CliError
        ``Package 'x' not found`` or ``No executable found``.
    """
    prefix = package_prefix(package)
    if os.sep in executable or executable in ('.', '..'):
        raise CliError(f"Invalid executable name '{executable}'")
    path = os.path.join(prefix, 'lib', package, executable)
    if os.path.isfile(path) and os.access(path, os.X_OK):
        return path
    raise CliError(f"No executable found: '{executable}' in package '{package}'")


def list_executables(package: str) -> List[str]:
    """Return the executables the package named ``package`` installs under ``lib/PKG``.

    Returns
    -------
    list of str
        Sorted names.
    """
    d = os.path.join(package_prefix(package), 'lib', package)
    if not os.path.isdir(d):
        return []
    paths = ((n, os.path.join(d, n)) for n in os.listdir(d))
    return sorted(n for n, p in paths if os.path.isfile(p) and os.access(p, os.X_OK))


def main(args: argparse.Namespace) -> int:
    """Exec the executable (signals then reach it directly).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments.

    Returns
    -------
    int
        Only on failure (the process is replaced on success).
    """
    if args.package_name not in list_packages():
        raise CliError(f"Package '{args.package_name}' not found")
    path = find_executable(args.package_name, args.executable_name)
    argv = list(args.argv)
    cmd = (args.prefix.split() if args.prefix else []) + [path] + argv
    try:
        if args.prefix:
            os.execvp(cmd[0], cmd)
        os.execv(path, cmd)
    except OSError as exc:
        raise CliError(f"Could not run '{path}': {exc.strerror}") from None
    return 1
