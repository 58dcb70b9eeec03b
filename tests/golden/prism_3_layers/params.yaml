run:
  part: prism
  layers: 3
  control_start: 1
  open_loop: false
  layer_timeout: 120.0
common:
  layer_thickness: 0.04
  nominal_power: 250.0
  min_power: 150.0
  max_power: 350.0
  max_change: 25.0
  sample_rate: 2000.0
  speed: 800.0
  hatch_spacing: 0.1
  voxel_size: 0.5
scanner_bridge: {}
sim_plant:
  mesh_size: 0.2
  window_layers: 4
voxelizer: {}
silc:
  gamma: 0.2
  reference: auto
