# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""package.xml checks: well-formed XML, format 3, valid manifest, SPDX licence, layout."""

import pathlib
import shutil
import subprocess

from catkin_pkg.package import parse_package
from lxml import etree
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = sorted(p.parent for p in (ROOT / 'src').glob('*/package.xml'))
EXPECTED = {'pbf_interfaces', 'pbf_core', 'pbf_sim_plant', 'pbf_camera', 'pbf_voxelizer',
            'pbf_silc', 'pbf_scanner_bridge', 'pbf_tools'}
SPDX = {'Apache-2.0', 'BSD-3-Clause', 'MIT'}


def test_every_package_is_present():
    assert {p.name for p in PACKAGES} == EXPECTED


@pytest.mark.linter
@pytest.mark.parametrize('pkg', PACKAGES, ids=lambda p: p.name)
def test_manifest(pkg):
    path = pkg / 'package.xml'
    # Well-formedness: xmllint where installed (as ament_xmllint does), lxml in any case.
    if shutil.which('xmllint'):
        res = subprocess.run(['xmllint', '--noout', str(path)], capture_output=True,
                             text=True, check=False)
        assert res.returncode == 0, res.stderr
    root = etree.parse(str(path)).getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    manifest = parse_package(str(path))
    manifest.validate()
    assert manifest.name == pkg.name
    assert manifest.licenses and all(str(lic) in SPDX for lic in manifest.licenses)
    build_type = manifest.get_build_type()
    if build_type == 'ament_python':
        assert (pkg / 'setup.py').is_file() and (pkg / 'resource' / pkg.name).is_file()
        cfg = (pkg / 'setup.cfg').read_text()
        assert f'install_scripts=$base/lib/{pkg.name}' in cfg
    else:
        assert build_type == 'ament_cmake' and (pkg / 'CMakeLists.txt').is_file()
