# Parameters of flat_registration_node. The `/**:` section applies whatever the node's name and namespace
# (a section named after the node is silently ignored once the node runs in a namespace).
# Live-tunable parameters (thresholds) can be changed with `ros2 param set`; the others are read at start.
/**:
  ros__parameters:
    # model
    method: flat                  # flat | fpfh_ransac | kiss_matcher | icp
    preset: indoor                # indoor | outdoor | path to a preset YAML
    weights: ''                   # '' = the preset's shipped weights
    device: auto                  # auto | cpu | cuda | cuda:N
    refinement: ''                # '' = the preset's (open3d, verified) | none | kiss_icp | open3d
    # preprocessing (0 = the preset's value)
    voxel_size: 0.0               # m
    max_points: 0
    range_crop_min: 0.0           # m, used when range_crop_max > 0
    range_crop_max: 0.0           # m, 0 = the preset's crop
    # matching and estimation (sentinels keep the preset's value)
    tau_c: -1.0
    max_correspondences: 0
    estimator: ''                 # '' | lgr | ransac | seeded_ransac
    heading_search_below_confidence: -1.0   # -1 = the preset's (0.03: search when the gate rejects), 0 = off
    time_budget_s: -1.0           # s per pair, search included; -1 = the preset's, 0 = the first estimate
    # input admission (live)
    min_points: 50
    max_input_points: 200000      # 0 = no cap
    input_silence_timeout: 10.0   # s: warn when a matched input stays silent (lost in transport); 0 = off
    # pairing
    mode: pair                    # pair | latest_target | sequential
    sync_tolerance: 0.05          # s (live)
    queue_size: 5
    keyframe_distance: 1.0        # m (live)
    keyframe_angle_deg: 10.0      # deg (live)
    keyframe_count: 10            # scans (live)
    # acceptance thresholds (live; 0 on a maximum = off)
    min_p_correct: -1.0           # default gate on the calibrated p_correct; -1 = the preset's, 0 = off
    min_inliers: 10
    min_inlier_ratio: 0.0
    max_rmse: 0.0                 # m
    min_confidence: 0.0
    min_fitness: 0.0
    max_icp_translation: 0.0      # m
    max_icp_rotation_deg: 0.0     # deg
    reject_degenerate: true
    # frames
    source_frame: ''              # '' = accept any frame
    target_frame: ''
    odom_frame: odom
    publish_tf: false
    # outputs
    publish_rejected: false       # live
    max_marker_lines: 500         # live
    diagnostics_period: 1.0       # s, ROS time
    # Fast DDS: the entry point applies config/fastdds.xml unless FASTRTPS_DEFAULT_PROFILES_FILE is set (docs/dds.md).
    # QoS: inputs default to sensor data (best effort, volatile, depth 5). Override per topic, e.g. for bags
    # replayed reliably or a transient-local submap publisher:
    # qos_overrides:
    #   /flat_registration_node/target:
    #     subscription:
    #       reliability: reliable
    #       durability: transient_local
