# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Docstring checks (ament_pep257, numpydoc convention) over this package."""

import pathlib

from ament_pep257.main import main
import pytest

PACKAGE_DIR = pathlib.Path(__file__).resolve().parents[1]
# numpydoc docstrings: pydocstyle's numpy convention; missing docstrings are left to review,
# as in the ament convention.
ARGS = ['--convention', 'numpy', '--add-ignore', 'D100', 'D101', 'D102', 'D103', 'D104',
        'D105', 'D106', 'D107']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=[str(PACKAGE_DIR)] + ARGS)
    assert rc == 0, 'Found code style errors / warnings'
