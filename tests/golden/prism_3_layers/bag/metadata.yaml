rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 3976154192
  files:
  - duration:
      nanoseconds: 3976154192
    message_count: 3777
    path: bag.mcap
    starting_time:
      nanoseconds_since_epoch: 1797151935054235728
  message_count: 3777
  relative_file_paths:
  - bag.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1797151935054235728
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 3
    topic_metadata:
      name: /pbf/power_table
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: pbf_interfaces/msg/PowerTable
      type_description_hash: 
        RIHS01_0085a84900de2588db510b4a1fcea9f35bfe13847c99007f1483519b55f5c876
  - message_count: 3
    topic_metadata:
      name: /pbf/layer_done
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: pbf_interfaces/msg/LayerDone
      type_description_hash: 
        RIHS01_8b13cf8aa17a5982af97170f0a5a65cc01c5a386f84b8c3707085648fbdff112
  - message_count: 3765
    topic_metadata:
      name: /pbf/melt_pool
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: volatile
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: pbf_interfaces/msg/MeltPoolFrame
      type_description_hash: 
        RIHS01_c5ff3df100178cf8b9e44585d048cbbc9964e344bf8e523df731a6707f6f960f
  - message_count: 3
    topic_metadata:
      name: /pbf/voxel_map
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: pbf_interfaces/msg/VoxelMap
      type_description_hash: 
        RIHS01_55a30f05856770640156c2da050eaeeb69f0d4828c13cee70d1b10a3aaca3d83
  - message_count: 3
    topic_metadata:
      name: /pbf/job
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 0
        durability: transient_local
        history: unknown
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: pbf_interfaces/msg/LayerJob
      type_description_hash: 
        RIHS01_b8e16dd7f0da7e84cc69b81d86114385034cf536feea05955a539a34f1d9d4ea
  version: 9
