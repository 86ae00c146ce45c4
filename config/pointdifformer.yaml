# Parameters of the PointDifformer odometry node (node name: pointdifformer).
#   .venv/bin/odometry_node --ros-args --params-file config/pointdifformer.yaml -r points:=/points
#   ros2 run pointdifformer_ros odometry_node --ros-args --params-file $(ros2 pkg prefix pointdifformer_ros)/share/pointdifformer_ros/config/pointdifformer.yaml
# These are the node's built-in defaults (a test keeps them equal). All are read once at startup.
pointdifformer:
  ros__parameters:
    model_path: ""              # exported model (.pt2); "" = the shipped model
    device: auto                # cpu | cuda | auto (cuda when available)
    # Preprocessing: the scan the model sees.
    num_points: 512             # points sampled per scan; must equal the model's N (shipped: 512)
    min_range: 2.0              # m
    max_range: 80.0             # m
    voxel_size: 0.3             # m; 0 disables voxel downsampling
    min_points: 100             # scans with fewer valid points are skipped
    seed: 0                     # sampling seed, the same for every scan
    samplings: 1                # K samplings per scan (seeds seed..seed+K-1), registrations averaged; cost x K
    # Odometry: the model proposes, the map refines (README "Which setting to pick").
    refinement: map             # map: refined against a local map (cm precision) | none: the model alone (paper)
    initial_guess: auto         # auto: model + constant velocity, best fit wins | model | velocity (no model pass)
    model_schedule: on_demand   # on_demand: the model only where KISS-ICP's velocity step fails its checks (~KISS-ICP's cost) | every_scan: every pair, the node waiting for it (~2x on a 2-core CPU)
    model_encode_ahead: false   # encode each new scan while the model is idle (faster answers; on a 2-core CPU every scan 12-15 % slower: for a GPU or spare cores)
    model_process: true         # the model in its own process, on another core beside the refinement
    model_threads: 1            # torch threads of that process for sampling and encoding (beside the refinement)
    model_register_threads: 0   # ... for the registration and for recovery; 0: auto (2 with float32 attention on a CPU at >= 512 points, else 1: docs/measurements.md, Speed)
    refinement_threads: 1       # KISS-ICP's registration and small_gicp: 1 leaves the other core to the model, same poses every run; more where cores are free (initial_guess velocity, a GPU; README, Which setting to pick), poses then move in the last bits
    model_passes: 1             # model passes per pair, each on the scan moved by the estimate so far; cost x passes
    velocity_step_gap: 0.45     # s; over a longer gap the velocity guess goes coarse to fine like the others, not straight into KISS-ICP's step (slow and often wrong from a poor prediction); 0: never
    velocity_step_fit: 0.25     # a prediction that fits the last scan below this (a knock) goes coarse to fine too, not into KISS-ICP's step; 0: never
    recovery_fit: 0.4           # the best initial guess fits below this (and the velocity and model guesses disagree): try the yaw hypotheses (docs/design.md, Recovery); 0 disables
    recovery_max_gap: 1.5       # s; ... and only over a gap since the last accepted scan up to this (longer: the gap explains the fit, and the recovery's time would lengthen the next gap); 0: any gap
    recovery_time_limit: 1.5    # s from a scan's arrival: no further hypothesis after it (a recovery blocks the stream; a scan over max_time_gap resets the chain); 0: no limit, replay's poses on any host
    recovery_yaws_deg: [30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 180.0]  # one model pass each; [] disables
    recovery_shift_m: 2.0       # then, still below recovery_fit: start again from the best moved +-2 m in x and y; 0 disables
    # Frames (REP-105). odom_frame is base_frame at the first scan.
    odom_frame: odom
    base_frame: ""              # "" = the cloud's own frame: odometry of the LiDAR (child_frame_id = its frame_id)
    lidar_frame: ""             # "" = the cloud's header.frame_id
    # With base_frame set, the pose of the LiDAR in it: [x, y, z, qx, qy, qz, qw] (floats, e.g. 0.0 not 0),
    # as a static TF base_frame -> lidar_frame. [] = unset: identity when base_frame is the LiDAR frame,
    # else looked up on TF (tf2_ros); with neither, the node warns and publishes nothing.
    base_to_lidar: []
    publish_tf: true            # odom_frame -> base_frame on /tf (when tf2_ros is importable)
    invert_tf: false            # publish base_frame -> odom_frame instead
    # Input.
    qos_reliability: best_effort  # best_effort (SensorDataQoS; also matches reliable publishers) | reliable
    queue_size: 2               # scans waiting for the model; when full the oldest is dropped
    # Outputs.
    path_length: 1000           # poses kept in ~/path; 0 disables ~/path
    covariance_mode: estimate   # estimate (refinement: Hessian + residual, accumulated on ~/odometry) | quality | constant
    covariance_constant: 0.01   # diagonal pose variance when covariance_mode is constant
    # Stamps.
    max_time_gap: 3.0           # s; forward gaps up to this are bridged, a larger jump resets the chain; 0 disables
    reset_on_backwards: true    # a stamp going backwards resets the chain (false: skip that scan)
    diagnostics_period: 5.0     # s between /diagnostics messages and log summaries
    use_sim_time: false         # stamp diagnostics with /clock (bag playback with --clock)
