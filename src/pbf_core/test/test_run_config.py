# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Tests of pbf_core.run_config: a run's parameter sections parsed and checked once."""

from pbf_core import geometry, plant
from pbf_core.run_config import (DEFAULTS, read_run_config, resolve_part, RunConfig,
                                 RunConfigError)
from pbf_core.scanpath import layer_hatch_angle, ScanParams
import pytest
import yaml


def test_defaults_part_defaults_file_then_options():
    config = RunConfig.from_mapping(None)
    assert (config.part, config.layers, config.control_start, config.open_loop) == (
        'prism', 30, 10, False)
    assert config.to_mapping() == DEFAULTS
    ell = RunConfig.from_mapping({'silc': {'gamma': 0.3}}, part='half_ellipsoid')
    assert ell.layers == 100 and ell.gamma == 0.3
    assert ell.section('sim_plant') == {'exposure_scale': 12.0}
    opts = RunConfig.from_mapping({'run': {'layers': 12, 'control_start': 4}}, layers=6,
                                  open_loop=True)
    assert (opts.layers, opts.control_start, opts.first_controlled_layer) == (6, 4, None)
    # written out whole and read back, the same configuration
    assert RunConfig.from_mapping(yaml.safe_load(yaml.safe_dump(ell.to_mapping()))) == ell


def test_node_values_are_common_then_the_node_section():
    config = RunConfig.from_mapping({'common': {'hatch_spacing': 0.12, 'min_power': 100.0},
                                     'scanner_bridge': {'hatch_spacing': 0.08}})
    bridge = config.node_values('scanner_bridge')
    assert bridge['hatch_spacing'] == 0.08 and bridge['min_power'] == 100.0
    assert config.hatch_spacing == 0.08                    # what the bridge scans with
    assert config.node_values('silc')['hatch_spacing'] == 0.12
    own = config.node_values('sim_plant', {'seed': 1, 'max_power': 400.0},
                             not_common=('min_power', 'max_power'))
    assert 'min_power' not in own and own['max_power'] == 400.0 and own['seed'] == 1
    assert config.node_values('voxelizer', {'voxel_size': 1.0})['voxel_size'] == 1.0
    with pytest.raises(KeyError):
        config.node_values('common')
    # a section read is a copy: the configuration cannot be changed through it
    config.section('common')['hatch_spacing'] = 9.0
    assert config.section('common')['hatch_spacing'] == 0.12


def test_hosts_and_restart_sections():
    one = RunConfig.from_mapping(None)
    assert not one.split_hosts and one.restart_policy == 'never' and one.link_loss == 0.0
    split = RunConfig.from_mapping({'hosts': {'layout': 'split', 'link_loss': 5,
                                              'placement': {'voxelizer': 'controller'}},
                                    'restart': {'policy': 'on-crash', 'max_restarts': 1}})
    assert split.split_hosts and split.link_loss == 5.0 and split.max_restarts == 1
    assert split.placement['voxelizer'] == 'controller' == split.placement['silc']
    assert split.placement['sim_plant'] == 'machine'
    assert split.host_names == ('machine', 'controller')


def test_with_sections_updates_a_copy():
    base = RunConfig.from_mapping(None)
    tuned = base.with_sections({'silc': {'gamma': 0.3}, 'run': {'open_loop': True}})
    assert tuned.gamma == 0.3 and tuned.open_loop and tuned.section('silc')['reference'] == 'auto'
    assert base.gamma == 0.2 and not base.open_loop
    with pytest.raises(RunConfigError, match='unknown sections'):
        base.with_sections({'camera': {}})


@pytest.mark.parametrize('data, options, message', [
    (['not', 'sections'], {}, 'p.yaml must hold a mapping of sections'),
    ({'camera': {}}, {}, "p.yaml: unknown sections ['camera']"),
    ({'silc': 0.2}, {}, 'p.yaml: section silc must be a mapping, got 0.2'),
    ({'run': {'layer': 3}}, {}, "p.yaml: unknown run keys ['layer']"),
    ({'run': {'layers': 0}}, {}, 'run.layers of p.yaml must be an integer >= 1, got 0'),
    ({'run': {'control_start': 2.5}}, {}, 'run.control_start of p.yaml must be an integer'),
    ({'run': {'open_loop': 'yes'}}, {}, 'run.open_loop of p.yaml must be true or false'),
    ({'run': {'layer_timeout': -1}}, {}, 'run.layer_timeout of p.yaml must be a number'),
    (None, {'layers': 0}, '--layers must be an integer >= 1, got 0'),
    (None, {'control_start': -1}, '--control-start must be an integer >= 0, got -1'),
    ({'hosts': {'layout': 'three'}}, {}, "hosts.layout must be one of one, split, got 'three'"),
    ({'hosts': {'link_loss': 5}}, {}, 'hosts.link_loss (--link-loss) needs hosts.layout: split'),
    ({'hosts': {'layout': 'split', 'link_loss': 100}}, {}, 'hosts.link_loss must be a percentage'),
    ({'hosts': {'placement': {'camera': 'machine'}}}, {}, "unknown processes ['camera']"),
    ({'hosts': {'layout': 'split', 'placement': {'silc': 'machine', 'recorder': 'machine',
                                                 'monitor': 'machine'}}}, {},
     "must name exactly two hosts for a split layout, got ['machine']"),
    ({'hosts': {'placement': {'silc': 'a b'}}}, {}, 'host names must be 1-12 letters or digits'),
    ({'restart': {'policy': 'always'}}, {}, 'restart.policy must be one of never, on-crash'),
    ({'restart': {'max_restarts': -1}}, {}, 'restart.max_restarts must be an integer >= 0'),
])
def test_bad_parameters_are_one_line_errors(data, options, message):
    with pytest.raises(RunConfigError) as err:
        RunConfig.from_mapping(data, 'p.yaml', **options)
    assert message in str(err.value) and '\n' not in str(err.value)


def test_a_check_against_the_part_refuses_what_no_node_could_run(tmp_path):
    with pytest.raises(RunConfigError, match='--part must be prism, half_ellipsoid or an '
                       "existing STL file, got 'nonsense'"):
        RunConfig.from_mapping(None, check=True, part='nonsense')
    with pytest.raises(RunConfigError, match=r'--layers 51: the part has 50 layers \(2 mm'):
        RunConfig.from_mapping(None, check=True, layers=51)
    with pytest.raises(RunConfigError, match='--control-start 30 is not before the run'):
        RunConfig.from_mapping(None, check=True, control_start=30)
    assert RunConfig.from_mapping(None, check=True, control_start=30, open_loop=True)
    bad = tmp_path / 'bad.stl'
    bad.write_text('not a mesh\n')
    with pytest.raises(RunConfigError, match=f'run.part of x.yaml: cannot load {bad}'):
        RunConfig.from_mapping({'run': {'part': 'bad.stl'}}, 'x.yaml', tmp_path, check=True)
    # unchecked (a run directory's file, read for its report) the part need not load
    assert RunConfig.from_mapping({'run': {'part': 'bad.stl'}}, base=tmp_path).part == str(bad)


def test_hatch_angle_is_the_bridges():
    for name in geometry.PART_PRESETS:
        part = geometry.make_part(name)
        config = RunConfig.from_mapping(None, part=name)
        for layer in (0, 1, 7):
            assert config.hatch_angle(layer, part) == pytest.approx(
                layer_hatch_angle(part, layer, ScanParams()))
    given = RunConfig.from_mapping({'scanner_bridge': {'hatch_angle': 10,
                                                       'layer_rotation': 67}})
    assert given.hatch_angle(3, geometry.prism()) == pytest.approx(31.0)
    # -1 is the bridge's "the part's default"
    minus = RunConfig.from_mapping({'scanner_bridge': {'hatch_angle': -1.0}})
    assert minus.hatch_angle(5, geometry.half_ellipsoid()) == pytest.approx(335.0 % 180.0)
    assert given.hatch_angle(3) == pytest.approx(31.0) and minus.hatch_angle(3) == 0.0


def test_read_run_config_and_its_errors(tmp_path):
    (tmp_path / 'params.yaml').write_text(yaml.safe_dump(
        {'run': {'part': 'half_ellipsoid', 'layers': 20},
         'silc': {'gamma': 0.25, 'reference': 41.5}}))
    config = read_run_config(tmp_path)
    assert (config.part, config.layers, config.gamma, config.reference) == (
        'half_ellipsoid', 20, 0.25, 41.5)
    assert config.make_part().name == 'half_ellipsoid'
    with pytest.raises(RunConfigError, match='cannot read'):
        read_run_config(tmp_path / 'missing')
    (tmp_path / 'params.yaml').write_text('run: [unclosed\n')
    with pytest.raises(RunConfigError, match='cannot read'):
        read_run_config(tmp_path)


def test_an_stl_part_is_found_beside_its_file_or_in_the_run_directorys_copy(tmp_path):
    assert resolve_part('prism', tmp_path) == 'prism'
    (tmp_path / 'ring.stl').write_text('solid\n')
    assert resolve_part('ring.stl', tmp_path) == str(tmp_path / 'ring.stl')
    moved = tmp_path / 'moved'
    (moved / 'part').mkdir(parents=True)
    (moved / 'part' / 'gear.stl').write_text('solid\n')
    assert resolve_part('/gone/run/part/gear.stl', moved) == str(moved / 'part' / 'gear.stl')


def test_plant_description_names_the_simulated_plant():
    default = plant.format_absorptivity_curve(plant.PAPER_MACHINE_CURVE)

    def described(sim):
        return RunConfig.from_mapping({'sim_plant': sim}).plant_description()

    assert "paper's machine" in described({'absorptivity_curve': default})
    for sim in ({}, {'absorptivity_curve': ''}):        # no curve: constant absorptivity
        assert described(sim).startswith('bare conduction')
    assert described({'absorptivity_curve': '150:0.3,350:0.4'}).startswith(
        'absorptivity curve 150:0.3,350:0.4 (not the default')
    assert 'unreadable' in described({'absorptivity_curve': 'x'})
