# All knobs of the pipeline, sectioned by stage.  This file is the `default` profile (the embedded
# simulator at the real datasets' sizes).  Other profiles are overrides in profiles/<name>.yaml,
# applied with `make repro PROFILE=mini` (see README).

# Which datasets run, and where their raw logs come from.
# source: `simulated` (the built-in simulator writes data/raw/<dataset>) or a path to a real copy
# (Euro-PVI: the folder with train.json/valtest.json; nuScenes: the dataroot holding v1.0-*/).
datasets:
  europvi:
    source: simulated       # simulated | real
    raw: data/raw/europvi   # folder ingest reads; for real data, the path of your copy
    timestamp_unit: auto    # unit of the integer timestamp strings: auto | s | ms | us | ns
    auto_step_range_s: [0.02, 2.0]   # auto: the unit that puts the median frame step in this range
    sensors_dir: sensors    # per-sequence sensor files (pose.json), relative to raw (or absolute)
    val_ids: data/europvi_val_ids.json   # official validation sequence ids of valtest.json
  nuscenes:
    source: simulated
    raw: data/raw/nuscenes  # the dataroot (holds v1.0-*/, samples/, maps/)
    version: v1.0-trainval  # v1.0-mini | v1.0-trainval
    json_chunk_mb: 16       # JSON parsed at once per table (bounds ingest's peak memory)
    category_map: {}        # your category name -> official nuScenes name, for renamed categories
                            # (e.g. {pedestrian.adult: human.pedestrian.adult}); unknown ones are reported

seed: 20210619

simulate:
  workers: 2                     # processes over sequences (the bytes written do not depend on it)
  europvi:
    n_train: 792                 # sequences of train.json (ids 0..n_train-1)
    n_valtest: 285               # sequences of valtest.json (ids: pvi.sim.europvi.valtest_ids)
    locations:                   # share of sequences; Belgium drives on the right
      brussels: {weight: 0.6, drive_side: right, utc_offset_h: 2, vehicle: pvi1}
      leuven: {weight: 0.4, drive_side: right, utc_offset_h: 2, vehicle: pvi1}
    start_time_us: 1557730800000000   # 2019-05-13T07:00Z: first frame of the first sequence
    gap_s: [20.0, 600.0]         # idle time between consecutive sequences of the timeline
    duration_s: [4.0, 11.0]      # uniform range of sequence lengths
    dt_s: 0.1                    # simulation step
    frame_step_s: 0.1            # annotated frames (10 Hz)
    burn_in_s: 1.0               # simulated before the first frame so that motion is settled
    origin_range_m: 2000.0       # |offset| of a sequence's world origin (per axis)
    world:
      curved_prob: 0.3
      curvature_per_m: [0.0008, 0.004]   # |1 / radius| of curved streets (250 .. 1250 m)
      street_width_m: [6.0, 9.0]         # carriageway, kerb to kerb (narrow European streets)
      one_way_below_m: 7.5               # narrower carriageways are one-way, the ego in the middle
      lane_width_m: 3.0
      ego_kerb_lane_prob: 1.0
      sidewalk_width_m: [2.0, 4.0]
      plaza_width_m: [0.0, 0.0]          # open pedestrian area between sidewalk and facade
      kerb_height_m: 0.12
      margin_m: 40.0                     # street before the ego's start and after its travel
      building_height_m: [6.0, 18.0]
      building_block_m: [6.0, 20.0]
      side_street_prob: 0.4
      side_street_width_m: [5.0, 8.0]
      parking_side_prob: 0.5
      parking_lane_width_m: 2.0
      parking_slot_m: 6.0
      parked_car_prob: 0.5               # per parking slot
      obstacles_per_seq: [1, 4]          # poles, bins, bollards, trees
      crosswalks_per_seq: [0, 2]
      crosswalk_width_m: [3.0, 4.0]
      static_objects_per_seq: [0, 0]     # annotated barriers / cones (not a Euro-PVI class)
    ego:
      speed_mps: [4.0, 9.0]              # desired speed
      initial_speed_frac: [0.7, 1.0]
      length_m: 4.7
      width_m: 1.85
      height_m: 1.6
      rear_overhang_m: 1.0               # rear bumper to the reference point (rear axle)
      yield_to_vru: true                 # yield at crosswalks and to predicted conflicts
      stop_prob: 0.0                     # sequences with a red light ahead
      stop_duration_s: [5.0, 15.0]
      stop_distance_m: [15.0, 40.0]
      pose_noise_m: 0.0
    idm:
      accel_mps2: 1.5
      comfort_decel_mps2: 2.5
      max_decel_mps2: 6.0
      min_gap_m: 2.0
      headway_s: 1.2
      delta: 4.0
      corridor_margin_m: 0.4
      predict_horizon_s: 3.0
      conflict_margin_s: 1.0
    vehicles:                            # other moving vehicles (not annotated in Euro-PVI)
      per_seq: [0, 0]
      speed_mps: [6.0, 10.0]
      truck_prob: 0.1
      spacing_m: [8.0, 30.0]
      same_lane_prob: 0.2
    peds:
      per_seq: [2, 10]
      speed_mps: [1.0, 1.6]              # heterogeneous desired speeds
      radius_m: [0.22, 0.28]
      child_prob: 0.05
      intent_weights: {walk: 0.25, cross: 0.55, turn: 0.08, stand: 0.12}
      crosswalk_prob: 0.5                # crossers that use a crosswalk when there is one
      group_prob: 0.15
      group_size: [2, 3]
      critical_gap_s: [0.5, 2.5]         # wanted beyond the time to clear the vehicle's lane
      decision_distance_m: 2.5
      hurry_factor: 1.5
      hurry_ttc_s: 2.0
      stand_duration_s: [2.0, 20.0]
      conflict_prob: 0.7                 # crossers timed to meet the ego (interaction selection)
      conflict_time_s: [0.0, 4.0]        # when a timed crosser reaches the kerb
      conflict_lead_s: [0.0, 3.0]        # the ego's remaining free-flow time to the crossing then
      approach_m: [0.0, 12.0]            # untimed crossers walk this far along before crossing
      spawn_behind_m: 10.0
      spawn_ahead_m: 10.0
      sidewalk_frac: [0.35, 0.85]        # lateral place on the sidewalk: 0 kerb .. 1 facade
      plaza_prob: 0.0
    bikes:
      per_seq: [0, 3]
      speed_mps: [3.0, 6.0]
      intent_weights: {along: 0.45, oncoming: 0.25, merge: 0.2, cross: 0.1}
      kerb_offset_m: 0.9
      swerve_m: 0.6
      overtake_slow: 0.8
      critical_gap_s: [0.3, 1.5]
      ahead_m: [5.0, 30.0]
    social_force:
      tau_ped_s: 0.5
      tau_bike_s: 1.0
      ped_a: 2.1                         # Helbing-Molnar pedestrian repulsion
      ped_b_m: 0.3
      anisotropy: 0.35
      ped_anticipation_s: 1.0            # collision prediction horizon of agent-agent forces
      contact_k: 60.0
      wall_a: 10.0
      wall_b_m: 0.2
      vehicle_a: 5.0
      vehicle_b_m: 0.8
      anticipation_s: 1.5
      ego_reaction_gain: 1.0             # scales the reactions of peds/bikes to vehicles
      slow_near_vehicle: 0.5
      slow_range_m: 2.0
      max_speed_factor: 1.3
      max_accel_ped_mps2: 2.0
      max_accel_bike_mps2: 2.0
      max_total_accel_bike_mps2: 4.0     # a bike brakes / swerves at most this hard (no 2 g spikes)
      group_a: 0.5
      lookahead_m: 2.0
    annotation:
      range_m: 40.0
      noise_m: 0.0015                    # white jitter (annotated tracks are fitted and smooth)
      noise_per_m: 0.00005
      drift_m: 0.04                      # slowly varying box-fit bias: most of the error
      drift_tau_s: 1.0
      dropout_prob: 0.03                 # per track: one occlusion gap
      dropout_frames: [2, 6]
      moving_speed_mps: 0.3
    sensors:                     # simulated camera + lidar files (pvi.sim.sensors; disk: README)
      enabled: true
      frame_offset: 4            # sensor frames 4, 9, 14, ...: the last observed frames of extract's
      frame_stride: 5            #   Euro-PVI windows (extract.europvi min_obs - 1, stride)
      skip_last_frames: 30       # no window ends in the last pred_len frames (extract.europvi.pred_len_s at 10 Hz)
      scenes_per_split: null     # (nuScenes only)
      camera:
        jpeg_quality: 85
        noise_sigma: 2.0         # pixel noise std, grey levels (uniform luminance noise)
        near_m: 0.1              # near clipping plane
        tile_m: 3.0              # faces cut into tiles of at most this (painter's order)
        max_range_m: 150.0       # solids beyond this are not drawn
        width: 1280              # Euro-PVI front camera, 10 Hz
        height: 806
        hfov_deg: 70.0           # ideal pinhole
        translation_m: [1.6, 0.0, 1.45]   # behind the windscreen, from the rear axle on the ground
        pitch_deg: 3.0           # optical axis tilted down
      lidar:                     # Velodyne HDL-64E-like, on the roof
        beams: 64
        elevation_deg: [-24.9, 2.0]   # lowest, highest beam (evenly spaced here)
        azimuth_step_deg: 0.8    # 450 columns (real HDL-64E: 0.08-0.35; coarser to fit the disk budget)
        min_range_m: 2.5         # the own vehicle
        max_range_m: 70.0
        range_noise_m: 0.02
        dropout_prob: 0.05
        intensity_noise: 5.0
        translation_m: [1.2, 0.0, 1.85]
        yaw_deg: 0.0
  nuscenes:
    n_train: 700                 # the first n_train official v1.0-trainval train scenes
    n_val: 150
    locations:                   # share of logs
      boston-seaport: {weight: 0.55, drive_side: right, utc_offset_h: -4, vehicle: n008}
      singapore-onenorth: {weight: 0.2, drive_side: left, utc_offset_h: 8, vehicle: n015}
      singapore-queenstown: {weight: 0.15, drive_side: left, utc_offset_h: 8, vehicle: n015}
      singapore-hollandvillage: {weight: 0.1, drive_side: left, utc_offset_h: 8, vehicle: n015}
    start_time_us: 1526000000000000   # 2018-05-11
    gap_s: [0.0, 0.0]            # (scenes: nuscenes.scene_gap_s)
    duration_s: [20.0, 20.0]
    dt_s: 0.1
    frame_step_s: 0.5            # keyframes (2 Hz)
    burn_in_s: 1.0
    origin_range_m: 0.0          # (scenes are placed on the location's map: nuscenes.map_extent_m)
    world:
      curved_prob: 0.2
      curvature_per_m: [0.0008, 0.003]
      street_width_m: [14.0, 22.0]       # wide multi-lane roads
      one_way_below_m: 0.0
      lane_width_m: 3.5
      ego_kerb_lane_prob: 0.9
      sidewalk_width_m: [3.0, 6.0]
      plaza_width_m: [0.0, 20.0]
      kerb_height_m: 0.15
      margin_m: 60.0
      building_height_m: [10.0, 40.0]
      building_block_m: [15.0, 50.0]
      side_street_prob: 0.5
      side_street_width_m: [8.0, 14.0]
      parking_side_prob: 0.4
      parking_lane_width_m: 2.2
      parking_slot_m: 6.5
      parked_car_prob: 0.3
      obstacles_per_seq: [1, 4]
      crosswalks_per_seq: [0, 1]
      crosswalk_width_m: [3.0, 5.0]
      static_objects_per_seq: [0, 12]    # [75, 95]: ~1.2 M sample_annotation rows like v1.0-trainval
    ego:
      speed_mps: [6.0, 13.0]
      initial_speed_frac: [0.7, 1.0]
      length_m: 4.9
      width_m: 1.9
      height_m: 1.7
      rear_overhang_m: 1.0
      yield_to_vru: true
      stop_prob: 0.3
      stop_duration_s: [5.0, 25.0]
      stop_distance_m: [20.0, 60.0]
      pose_noise_m: 0.0
    idm:
      accel_mps2: 1.5
      comfort_decel_mps2: 2.5
      max_decel_mps2: 6.0
      min_gap_m: 2.0
      headway_s: 1.4
      delta: 4.0
      corridor_margin_m: 0.4
      predict_horizon_s: 3.0
      conflict_margin_s: 1.0
    vehicles:
      per_seq: [2, 8]
      speed_mps: [6.0, 13.0]
      truck_prob: 0.15
      spacing_m: [10.0, 40.0]
      same_lane_prob: 0.2
    peds:
      per_seq: [4, 16]
      speed_mps: [1.0, 1.6]
      radius_m: [0.22, 0.28]
      child_prob: 0.05
      intent_weights: {walk: 0.5, cross: 0.15, turn: 0.05, stand: 0.3}
      crosswalk_prob: 0.7
      group_prob: 0.15
      group_size: [2, 3]
      critical_gap_s: [1.0, 3.0]
      decision_distance_m: 2.5
      hurry_factor: 1.5
      hurry_ttc_s: 2.0
      stand_duration_s: [5.0, 30.0]
      conflict_prob: 0.3
      conflict_time_s: [0.0, 10.0]
      conflict_lead_s: [0.0, 3.0]
      approach_m: [0.0, 12.0]
      spawn_behind_m: 40.0
      spawn_ahead_m: 40.0
      sidewalk_frac: [0.3, 0.9]
      plaza_prob: 0.7
    bikes:
      per_seq: [0, 1]
      speed_mps: [3.0, 6.0]
      intent_weights: {along: 0.5, oncoming: 0.4, merge: 0.05, cross: 0.05}
      kerb_offset_m: 0.9
      swerve_m: 0.5
      overtake_slow: 0.9
      critical_gap_s: [1.0, 3.0]
      ahead_m: [10.0, 60.0]
    social_force:
      tau_ped_s: 0.5
      tau_bike_s: 1.0
      ped_a: 2.1
      ped_b_m: 0.3
      anisotropy: 0.35
      ped_anticipation_s: 1.0            # collision prediction horizon of agent-agent forces
      contact_k: 60.0
      wall_a: 10.0
      wall_b_m: 0.2
      vehicle_a: 3.0
      vehicle_b_m: 0.8
      anticipation_s: 1.5
      ego_reaction_gain: 0.2             # weak reactions
      slow_near_vehicle: 0.3
      slow_range_m: 2.0
      max_speed_factor: 1.3
      max_accel_ped_mps2: 2.0
      max_accel_bike_mps2: 2.0
      max_total_accel_bike_mps2: 4.0     # a bike brakes / swerves at most this hard (no 2 g spikes)
      group_a: 0.5
      lookahead_m: 2.0
    annotation:
      range_m: 50.0
      noise_m: 0.04
      noise_per_m: 0.0006
      drift_m: 0.03
      drift_tau_s: 2.0
      dropout_prob: 0.02
      dropout_frames: [1, 2]
      moving_speed_mps: 0.3
    sensors:                     # simulated CAM_FRONT + LIDAR_TOP files (pvi.sim.sensors)
      enabled: true
      frame_offset: 0            # every key frame of the scenes that get files
      frame_stride: 1
      skip_last_frames: 0
      scenes_per_split: 10       # the first 10 train and 10 val scenes; the others stay missing_file
      camera:                    # the rig is the real n015 calibration (pvi.sim.nuscenes.CALIBRATION)
        jpeg_quality: 85
        noise_sigma: 2.0
        near_m: 0.1
        tile_m: 3.0
        max_range_m: 150.0
        width: null
        height: null
        hfov_deg: null
        translation_m: null
        pitch_deg: null
      lidar:                     # Velodyne HDL-32E-like
        beams: 32
        elevation_deg: [-30.67, 10.67]
        azimuth_step_deg: 0.4    # 900 columns (real HDL-32E: ~0.33 at 20 Hz)
        min_range_m: 2.5
        max_range_m: 70.0
        range_noise_m: 0.02
        dropout_prob: 0.05
        intensity_noise: 5.0
        translation_m: null
        yaw_deg: null
    nuscenes:                    # format details
      scenes_per_log: 12
      scene_gap_s: [5.0, 120.0]
      log_gap_s: [3600.0, 259200.0]
      map_extent_m: 2000.0       # each location's map covers [0, extent]^2 (global frame)
      map_resolution_m: 1.0      # m per pixel of the semantic_prior PNGs (real: 0.1)
      lidar_pts_per_m2_at_1m: 3000.0
      radar_pts_per_m2_at_1m: 20.0
      cam_offset_us: [30000, 40000]     # CAM_FRONT fires this long before the LIDAR_TOP keyframe
      keyframe_jitter_us: 0

ingest:
  strict: false          # true: any quarantine row of severity `defect` fails the stage (`info` rows:
                         # frame / track gaps, jittered steps, absent sensor files, never fail it)
  frame_step_tolerance: 0.3   # a frame step further than this (x dt) from a whole number is reported
  sequence_dt_tolerance: 0.02 # a sequence whose measured frame step differs from the dataset's median
                              # step by more than this (relative) is on another clock (time unit, frame
                              # rate): dropped and named (keep it <= extract.dt_rel_tolerance)
  position_resolution_m: 0.001  # coordinates must be representable to this in float64 (|x| < 2^43 m
                                # at 1 mm); larger ones (1e39 and the like) are dropped rows
  max_range_m: 1000.0    # a row further than this from its frame's ego (no ego: from its sequence's
                         # median position) is dropped: lidar sees ~100 m, real tracks stay far inside
  max_speed_mps:         # a step faster than this is an implausible jump: a lone outlier row is dropped,
    ped: 15.0            # otherwise the track is cut there (rows after it: instance <id>#1, ...);
    bike: 30.0           # ego jumps are only reported.  Generous: a sprint is ~10 m/s, annotation
    vehicle: 80.0        # noise at 2 Hz a few m/s
    other: 80.0
    ego: 80.0
  max_rows_printed: 50   # quarantine rows listed on the terminal (all are in quarantine.csv)
  max_drop_share: 0.05   # loss budget: the stage fails (exit 1, no tables written) when it keeps less than
                         # 1 - this of the non-ego annotation rows or tracks it read (a dropped, or kept but
                         # unclassified, record counts as lost); the message names the main causes and fixes
  # Reader options of formats that are not (yet) in `datasets` (adding datasets.ethucy with raw:
  # would add its DVC stages; keys given there override these).
  europvi:
    pose_tolerance_m: 2.0      # pose.json translation vs the ego's annotated position (median x-y distance):
                               # further apart, the two are not in one frame (UTM annotations, local poses):
                               # a defect row, the sequence's ego yaw and sensor poses NaN
  ethucy:
    frame_period_s: 0.04       # seconds per frame id (25 fps video: 10 ids = 0.4 s)
    # file-stem prefix -> seconds per frame id, for files on another frame clock.  The Social-GAN /
    # Trajectron++ files need none (all step 10 ids = 0.4 s); the original ETH obsmat (ids step 6
    # at 15 fps) needs {biwi_eth: 0.0666666667}.
    frame_period_overrides: {}

extract:
  # Lengths in frames (obs_len, pred_len, min_obs, stride) or in seconds (obs_len_s, ...: n positions
  # ending at t last n x dt, turned into frames at the measured step, so a 20 Hz recording gets the same
  # 0.5 s + 3 s windows as the 10 Hz release; a duration that is not a whole number of steps is an error).
  europvi:
    obs_len_s: 0.5       # observed positions incl. t: 5 at 10 Hz (the paper's 0.5 s)
    pred_len_s: 3.0      # 30 at 10 Hz
    min_obs_s: 0.5       # a target has the whole observation
    stride_s: 0.5        # between consecutive windows of a sequence (5 frames at 10 Hz)
  nuscenes:
    obs_len_s: 5.0       # up to 10 positions at 2 Hz (25 at 5 Hz: nuScenes-format data on another keyframe rate)
    pred_len_s: 3.0      # 6 at 2 Hz
    min_obs_s: 1.0       # at least 2 positions at 2 Hz (0.5 s of motion)
    stride: 1            # every keyframe (frames)
  ethucy:
    obs_len: 8           # 3.2 s at 2.5 Hz (Social-GAN protocol)
    pred_len: 12         # 4.8 s
    min_obs: 8
    stride: 1
  protocols: [leak_free, paper]
  keep_classes: [ego, ped, bike]   # classes that enter windows (vehicles / other are left out)
  dt_rel_tolerance: 0.02           # sequences' measured dt may differ this much (relative) from their median
  clock_tolerance_steps: 0.05      # real clocks: a duration (horizon, transfer / joint frame step over the
                                   # predicted horizon) within this fraction of a step of a whole number of
                                   # the windows' measured steps is that number (3 s at 10 Hz with 0.04 %
                                   # drift is 0.012 steps off); < 0.5 keeps the rounding unambiguous
  position_resolution_m: 0.001     # windows hold float32 offsets from a per-window float64 origin; an
                                   # offset float32 cannot hold to this is an error naming the agent
  max_sequence_frames: 1000000     # a sequence spanning more frames (first .. last) is dropped with a row in
                                   # <windows>/quarantine.csv: ~28 h at 10 Hz (real: minutes); one timestamp
                                   # with an extra digit spans ~1e11 frames (a 1 TiB grid)
  max_sequence_mib: 8192           # a sequence whose dense arrays (instances x frames grid, windows) would
                                   # need more (estimated) is dropped likewise: 1000 instances x 200,000 frames
  plausible_step_s: [0.01, 10.0]   # a dataset frame step outside this (100 Hz .. 0.1 Hz) is an error naming the
                                   # time-unit setting (datasets.europvi.timestamp_unit: ms read as us is 1000x)

split:
  nuscenes_val_fraction: 0.15   # of the official train scenes, held out for model selection
  europvi_require_all_val_ids: true   # error if an official val id is not a valtest sequence
  ethucy_test_scene: eth        # held-out scene of the leave-one-out protocol (eth|hotel|univ|zara1|zara2)
  split_file: null              # your own split file: CSV `sequence,split` (or JSON {sequence: split});
                                # assigns the sequences it lists (e.g. scenes outside nuScenes' official
                                # lists), the dataset's rule splits the rest.  DVC tracks this path, not
                                # the file's content: after editing the file, `dvc repro -f split@<ds>`

stats:
  accel_smooth_s: 0.5           # centred moving average before differentiating (Fig. 3 right)
  distance_bins_m: [0, 5, 8, 12, 20, 30, 50]
  brake_decel_mps2: 1.0
  brake_radius_m: 10.0
  closest_within_m: [8.0, 20.0]   # report the fraction of tracks whose closest approach is within each
  figure_dpi: 100
  json_digits: 4                # floats in dataset_stats.json are rounded to this many decimals

render:                         # camera crops + lidar BEVs of every prediction target (pvi.sensors)
  workers: 2                    # processes over sequences (the bytes written do not depend on it)
  max_task_targets: 2000        # targets per worker task (a sequence or frame with more is split): bounds a
                                # task's arrays at ~56 MB (28 KB a target); the bytes do not depend on it
  frame_check:                  # a sequence whose targets are implausibly placed for its sensors gets a defect
    min_targets: 5              #   row in quarantine.csv (annotations and ego poses in different frames?):
    range_m: 200.0              #   >= far_share of its targets farther than range_m from the sensor record's
    far_share: 0.5              #   ego position (lidar ~100 m), or every one out of view and with an empty BEV
  max_sensor_file_mb: 256       # a larger camera image / lidar sweep is quarantined unread (real: 0.1 .. 5 MB;
                                #   every worker would read it whole into memory)
  crop_px: 256                  # square crop of the full image centred at the target (paper: 256)
  out_px: 64                    # the crop is area-resized to this side before storing (12 KB/target)
  bev_size_m: 5.0               # BEV side, centred at the target (paper: 5 m x 5 m)
  bev_res_m: 0.125              # BEV cell side (40 x 40 cells; 9.6 KB/target at 3 float16 channels)
  bev_max_height_m: 3.0         # returns higher above ground are left out (canopies, facades above)
  bev_north: true               # also write bev_north.npy: the same BEV north-up (world axes, no ego heading
                                #   in its axes) for runs with model bev_frame: north (+9.6 KB/target)
  scene:                        # SoPhie's physical-attention input (pvi.sensors.scene; docs/models.md): a
                                # north-up top-view raster per target, wider than the 5 m BEV
    size_m: 20.0                # side, centred at the target (the 5 m BEV holds a building / parked car
                                #   for few targets: docs/models.md)
    res_m: 0.625                # cell side (32 x 32 cells)
    source:                     # per dataset: map = a drivable-area map of the static world (1 channel; no ego
      europvi: map              #   information): nuScenes its location's maps/*.png, Euro-PVI the simulator's
      nuscenes: map             #   <sensors_dir>/<file>/<seq>/map.png (the REAL Euro-PVI has none: the stage stops
                                #   and says so); lidar = the ego's sweep, non-ground returns (3 BEV channels):
                                #   its density and shadows tell a P-P model where the ego is (docs/models.md)
    map_res_m: 1.0              # metres per pixel of the nuScenes maps/*.png: the simulator's
                                #   (simulate.nuscenes.nuscenes.map_resolution_m); real nuScenes: 0.1
  sensors:                      # names of the front camera / lidar in the normalised sensors table
    europvi: {camera: camera, lidar: lidar}
    nuscenes: {camera: CAM_FRONT, lidar: LIDAR_TOP}
  ground:                       # ground removal (pvi.sensors.lidar): numpy RANSAC seeded by `seed`
    distance_threshold_m: 0.15  # RANSAC inlier distance to the plane
    num_iterations: 100         # random triples (ground ~50% of candidates: miss prob ~1e-6)
    fit_radius_m: 30.0          # fit on returns within this horizontal range of the lidar ...
    candidate_max_z_m: 0.5      # ... and below this height in the vehicle frame (walls, cars out)
    max_fit_points: 4000        # candidates thinned by a fixed stride to at most this many
    min_fit_points: 200         # fewer candidates: height rule (plane z = 0 of the vehicle frame)
    max_tilt_deg: 15.0          # a steeper fitted plane is rejected: height rule
    ground_clearance_m: 0.25    # returns lower than this above the plane are ground (kerbs too)
  contact_sheet:                # reports/figures/sensor_samples.png (render stage of europvi)
    n_targets: 16               # simulated Euro-PVI test-split targets shown (in view, with lidar)
    split: test
    real_keyframe: ../shared/data/real/nuscenes-keyframe   # one real nuScenes panel; missing: said so
    real_max_base_m: 0.5        # the real panel shows a pedestrian whose box bottom is this near z = 0
    dpi: 100

protocol: leak_free             # leak_free | paper (DESIGN.md, "Evaluation protocol")

# Hyper-parameters per method. Runs refer to them by YAML alias, so a stage depends only on the
# method it trains (changing one method's param re-runs only its stages).
models:
  cv: &cv {}
  cv_sampled: &cv_sampled
    speed_sigma: 0.15          # relative speed noise (fraction of observed speed)
    heading_sigma_rad: 0.15    # heading noise (rad)
    min_speed_mps: 0.3         # below this speed the noise is absolute (m/s)
  cvae: &cvae                  # pvi.models.cvae (no interactions: pp/pv false)
    beta: 1.0                  # with beta_over_pred_len: KL weight 1 / pred_len against the per-step MEAN NLL
    beta_over_pred_len: true   #   (the released reduction) = the ELBO, the same objective on both datasets
    loss_classes: [ped, bike]  # agents whose future NLL is trained
    latent_dim: 32             # z per agent (paper appendix)
    embed_dim: 32              # Linear(4 -> 32) input embedding of the encoders
    hidden: 128                # encoder / posterior / decoder LSTM units (paper appendix)
    class_dim: 8               # class embedding concatenated to every encoder step (0: none)
    mlp_hidden: 128            # prior / posterior MLP hidden units (-> 2 * latent_dim)
    vel_scale_mps: 2.0         # velocity scale of the encoder inputs and decoder outputs (m/s)
    acc_scale_mps2: 2.0        # acceleration scale of the encoder inputs (m/s^2)
    sigma_min_m: 0.01          # lower bound of the decoder's per-step displacement sigma (m)
    rho_max: 0.95              # |rho| bound of the decoder's bivariate Gaussian
    sigma_param: softplus      # sigma = sigma_min_m + softplus(raw) | exp (the release: exp, sigma_min_m 0, rho_max 1)
    posterior_obs: velocity    # the posterior LSTM's observed steps: velocity | acceleration (the release)
    class_merge: step          # class embedding at every encoder step | after: merged after the observation
                               #   LSTM, none in the posterior's (the release)
    sample_noise: true         # sample: true = draw every step's displacement from the decoder's Gaussian
                               # and integrate (the release); false = the integrated means per z
    lr_decay_per_step: 0.9999  # exponential lr decay per optimiser step (paper appendix)
  beta_cvae: &beta_cvae        # the same model with beta 0.1
    <<: *cvae
    beta: 0.1                  # paper: 0.08-0.12 works, in the released units (KL against ONE step's NLL)
    beta_over_pred_len: false
  joint_beta_cvae: &joint_beta_cvae   # pvi.models.joint_cvae (paper Eq. 2-5); paper: train.lr 3.0e-3
    <<: *cvae
    beta: 0.1                  # paper: 0.08-0.12 works, in the released units (KL against ONE step's NLL)
    beta_over_pred_len: false
    loss_classes: [ego, ped, bike]   # the ego's future is a training target (never a test input)
    attn_hidden: 64            # social / latent attention hidden units (paper appendix)
    pos_scale_m: 10.0          # relative positions are divided by this in the attention keys (m)
    prior_chain: release       # training-time prior of the KL: release = its own chain of draws (released
                               #   JointPrior; no future reaches it) | teacher_forced = at the posterior's latents
    chain_query: true          # the latent chains' attention scores read x_i / h_i | false: the release's
                               #   fc_e(enc_j) + fc_l(p_j - p_i) (the social attention keeps its query)
    social_self: false         # true: the social attentions also attend over agent i itself (the release's window incl. i)
  trajectron_pp: &trajectron_pp   # pvi.models.trajectron (released config/config.json, pedestrians); train.lr 3.0e-3 (nuScenes int_ee)
    history_dim: 32            # enc_rnn_dim_history: LSTM over [position, velocity, acceleration]
    edge_dim: 32               # enc_rnn_dim_edge: one LSTM per edge type (PED-PED if pp, PED-EGO if pv)
    future_dim: 32             # enc_rnn_dim_future: bi-LSTM over the future (posterior)
    decoder_dim: 128           # dec_rnn_dim: GRU decoder
    n_latent: 25               # K: discrete latent values
    p_z_x_hidden: 32           # p(z|x) MLP hidden units
    q_z_xy_hidden: 32          # q(z|x,y) MLP hidden units (issue; released config: null = 0, one Linear)
    rnn_dropout: 0.25          # 1 - rnn dropout_keep_prob 0.75
    mlp_dropout: 0.1           # 1 - MLP_dropout_keep_prob 0.9
    log_p_yt_max: 6.0          # per-step log-likelihood clip
    kl_min: 0.07               # free bits: batch-mean KL clamped below
    kl_weight_start: 0.0       # KL weight: sigmoid from start ...
    kl_weight: 100.0           # ... to this, ...
    kl_crossover: 400.0        # ... centred at this optimiser step, ...
    kl_sigmoid_divisor: 4.0    # ... width kl_crossover / divisor
    z_logit_clip_start: 0.05   # latent logit clip (training): sigmoid from start ...
    z_logit_clip_final: 5.0    # ... to this, ...
    z_logit_clip_crossover: 300.0   # ... centred at this step, ...
    z_logit_clip_divisor: 5.0  # ... width crossover / divisor
    ped_radius_m: 10.0         # PED-PED attention radius (nuScenes preprocessing; ETH/UCY 3.0)
    ego_radius_m: 20.0         # PED-VEHICLE attention radius (nuScenes preprocessing)
    ped_pos_std: 1.0           # future position standardisation (m)
    ped_vel_std: 2.0           # pedestrian velocity standardisation (m/s)
    ped_acc_std: 1.0           # pedestrian acceleration standardisation (m/s^2)
    ego_vel_std: 15.0          # vehicle velocity standardisation (m/s)
    ego_acc_std: 4.0           # vehicle acceleration standardisation (m/s^2)
    lr_decay_per_step: 0.9999  # learning_decay_rate per optimiser step
    min_lr: 1.0e-5             # min_learning_rate: floor of the decayed lr
    grad_clip_value: 1.0       # grad_clip, BY VALUE (the run's train.grad_clip_norm should stay null)
    augment_rotation_step_deg: 15.0   # training windows turned about their origin by k x 15 deg, k uniform
                               #   (release: scene.augment, 24 rotations); 0: no augmentation
  social_gan: &social_gan     # pvi.models.social_gan (released SGAN-20VP-20); train.lr 1.0e-3 is the generator's
    embedding_dim: 16          # Linear(2 -> 16) of velocities / relative positions
    encoder_h_dim: 32          # encoder LSTM (encoder_h_dim_g)
    decoder_h_dim: 32          # decoder LSTM (decoder_h_dim_g)
    mlp_dim: 64                # context MLP and discriminator classifier hidden units
    bottleneck_dim: 32         # pooled social vector
    pool_hidden_dim: 512       # pre-pooling MLP hidden layer (hard-coded in the release)
    noise_dim: 8
    noise_mix_type: global     # global: one noise vector per window | agent
    disc_h_dim: 64             # discriminator LSTM (encoder_h_dim_d), d_type local
    best_k: 20                 # variety loss: best of k samples
    l2_weight: 1.0             # variety loss weight (l2_loss_weight)
    variety_step_s: 0.4        # variety loss on displacements over this step: the release's ETH/UCY frame step, so its
                               #   weight against the adversarial term is the release's at any frame rate; null: the data's dt
    d_steps: 2                 # discriminator updates per generator update
    d_lr: 1.0e-3               # discriminator Adam lr
    g_clip_norm: 1.5           # generator gradient L2 clip (the run's train.grad_clip_norm must stay null)
    d_clip_norm: null          # discriminator clip (released: none)
    real_label_min: 0.7        # label smoothing: real targets ~ U(0.7, 1.2)
    real_label_max: 1.2
    input_units: displacement  # sequences of encoder / decoder / discriminator: displacement (m per data step, the release) |
                               #   velocity (m/s): Euro-PVI sgan_pp plateaus 14.5 % worse (docs/models.md, A/B)
    d_logit_relu: false        # true: a ReLU after the discriminator's logit, as the release's make_mlp
    alternate_batches: false   # true: the release's schedule, d_steps batches update D once each, the next one G
  sophie: &sophie              # pvi.models.sophie: Social-GAN losses, social + physical attention (visual: scene)
    <<: *social_gan
    encoder_h_dim: 64          # SoPhie: hidden 64
    decoder_h_dim: 64
    disc_h_dim: 64
    n_slots: 64                # distance-ordered neighbour slots incl. self (public code MAX_PEDS)
    scene_channels: null       # C of the render stage's scene.npy; null: taken from the data (recorded in config.json)
    scene_px: 32               # scene rasters are resized to this input size (render.scene: 32 cells)
    scene_cnn_channels: [16, 32]   # one VGG-like block (3x3 conv + ReLU, 2x2 max-pool) per entry: 8 x 8 cells
    scene_convs_per_block: 1   # convs per block
    physical_attn_hidden: 32   # hidden units of the additive attention over the cells
  joint_beta_cvae_visual: &joint_beta_cvae_visual   # Joint-beta-cVAE + {Camera, Lidar} (pvi.models.joint_cvae)
    <<: *joint_beta_cvae
    visual_dim: 32             # embedding per modality, concatenated to the prior / posterior inputs
    camera_px: 32              # camera crops are resized to this input size (CPU-sized; VGG-16: 224)
    bev_px: 32                 # lidar BEV rasters are resized to this input size
    visual_pixels: keep        # keep | zero: crops and BEVs replaced by zeros at the model input, their masks
                               #   (present / missing: the camera's is "in the ego's field of view") kept
    bev_frame: ego             # ego | north: the BEV read, rows along the ego heading (bev.npy) or north-up
                               #   (bev_north.npy, render.bev_north)
    bev_channels: null         # C of the render stage's bev.npy; null: taken from the data (recorded in config.json)
    cnn_channels: [16, 32, 32] # one VGG-like block (3x3 conv + ReLU, 2x2 max-pool) per entry
    cnn_convs_per_block: 1     # convs per block (VGG-16: 2-3)

# The train/evaluate matrix: every run below is trained and evaluated on every dataset.
# Stage names are train@<dataset>-<run>; MLflow run names <dataset>/<run>.
# method: a key of pvi.models.MODELS; pp / pv: pedestrian-pedestrian / pedestrian-ego interactions
# (pv: false removes the ego from the inputs); visual: none | camera | lidar | camera+lidar;
# model: the method's hyper-parameters; train (optional): overrides of the `train` section.
runs:
  cv:         {method: cv, pp: false, pv: false, visual: none, model: *cv, train: {max_steps: 0, seeds: [0]}}   # deterministic: one seed
  cv_sampled: {method: cv_sampled, pp: false, pv: false, visual: none, model: *cv_sampled, train: {max_steps: 0}}
  # pp = P-P only, pppv = P-P + P-V (paper Table 2); train.lr: one rule for every method, its release's
  # value (its paper's without a release) and Joint-beta-cVAE's for its ablations cVAE / beta-cVAE
  # (pvi.models.registry.RELEASED_LR, checked by tests/unit/test_hyperparameters.py)
  sgan_pp:     {method: social_gan, pp: true, pv: false, visual: none, model: *social_gan, train: {lr: 1.0e-3}}
  sgan_pppv:   {method: social_gan, pp: true, pv: true, visual: none, model: *social_gan, train: {lr: 1.0e-3}}
  tpp_pp:      {method: trajectron_pp, pp: true, pv: false, visual: none, model: *trajectron_pp, train: {lr: 3.0e-3}}
  tpp_pppv:    {method: trajectron_pp, pp: true, pv: true, visual: none, model: *trajectron_pp, train: {lr: 3.0e-3}}
  cvae:        {method: cvae, pp: false, pv: false, visual: none, model: *cvae, train: {lr: 3.0e-3}}
  beta_cvae:   {method: beta_cvae, pp: false, pv: false, visual: none, model: *beta_cvae, train: {lr: 3.0e-3}}
  jbcvae_pp:   {method: joint_beta_cvae, pp: true, pv: false, visual: none, model: *joint_beta_cvae, train: {lr: 3.0e-3}}
  jbcvae_pppv: {method: joint_beta_cvae, pp: true, pv: true, visual: none, model: *joint_beta_cvae, train: {lr: 3.0e-3}}
  # ablation (issue 27; not in the paper): P-P+P-V with the ego only as a partner -- in the attentions and in
  # slot 0 of the latent chains, its posterior and KL as every agent's -- but its future no NLL target; with
  # jbcvae_pp / jbcvae_pppv it splits the P-V gain into "the ego as a partner" and "the ego's future as a loss
  # target".  Not selected by any paper row, claim or figure (pvi/report/paper_numbers.json "ablations").
  jbcvae_pppv_egoctx:
    method: joint_beta_cvae
    pp: true
    pv: true
    visual: none
    model: {<<: *joint_beta_cvae, loss_classes: [ped, bike]}
    train: {lr: 3.0e-3}
  # oracle ablation (issue 27; not in the paper): P-P+P-V with the ego's FUTURE (the plan a self-driving car knows)
  # conditioning every other agent's latents (models.joint_beta_cvae.ego_plan); jbcvae_pp -> _plan is how much the
  # ego's motion can tell a model at most, jbcvae_pppv -> _plan what its 0.5 s of observation misses of that.
  # Not selected by any paper row, claim or figure (pvi/report/paper_numbers.json "ablations").
  jbcvae_pppv_plan:
    method: joint_beta_cvae
    pp: true
    pv: true
    visual: none
    model: {<<: *joint_beta_cvae, ego_plan: true}
    train: {lr: 3.0e-3}

# SoPhie (social + physical attention over the render stage's scene raster, render.scene): the
# train_scene / evaluate_scene stages, on every dataset, with data/features/<dataset>.  Same fields as runs.
scene_runs:
  sophie_pp:   {method: sophie, pp: true, pv: false, visual: scene, model: *sophie, train: {lr: 1.0e-3}}
  sophie_pppv: {method: sophie, pp: true, pv: true, visual: scene, model: *sophie, train: {lr: 1.0e-3}}

# Runs with camera / lidar input: the train_visual / evaluate_visual stages, over visual_datasets
# only (the sensors exist in full only for Euro-PVI).  They also read data/features/<dataset> (the
# render stage's output).  Same fields as runs.
visual_datasets: [europvi]
visual_runs:
  jbcvae_pppv_camlidar: {method: joint_beta_cvae, pp: true, pv: true, visual: camera+lidar, model: *joint_beta_cvae_visual, train: {lr: 3.0e-3}}
  # ablation (issue 27; not in the paper): the same run with every crop and BEV zeroed at the model input and
  # the masks kept, so it gets the geometry of the visual inputs (which targets are in the camera's view / have a
  # BEV) and no vision; jbcvae_pppv -> _blind -> _camlidar splits the camera + lidar gain into that geometry and
  # vision.  Not selected by any paper row, claim or figure (pvi/report/paper_numbers.json "ablations").
  jbcvae_pppv_camlidar_blind:
    method: joint_beta_cvae
    pp: true
    pv: true
    visual: camera+lidar
    model: {<<: *joint_beta_cvae_visual, visual_pixels: zero}
    train: {lr: 3.0e-3}
  # ablation (issue 27; not in the paper): the camera + lidar run with the BEV north-up (world axes) instead of
  # along the ego heading: jbcvae_pppv_camlidar -> _north is what the ego heading in the BEV's axes adds.
  jbcvae_pppv_camlidar_north:
    method: joint_beta_cvae
    pp: true
    pv: true
    visual: camera+lidar
    model: {<<: *joint_beta_cvae_visual, bev_frame: north}
    train: {lr: 3.0e-3}

train:
  device: cpu                  # cpu | cuda (an error when CUDA is asked and not available)
  # Budget (docs/results.md "Training budget"; bench/learning_curves.py measures where each run plateaus):
  max_steps: 1500              # optimiser steps at most (batches of batch_size windows); 0: no optimisation; 1500: 12 of 14
                               #   learning curves at the cosine recipe stop on the plateau at 900-1450 (docs/results.md "Learning curves")
  val_every_steps: 50          # validate, select, checkpoint and test the plateau every this many steps (and at the last)
  plateau_patience: 5          # P: stop once the last P validations improved the best selection metric ...
  plateau_min_rel_improvement: 0.01   # ... by at most this fraction ("< 1 % better over the last 5"); patience null: never stop early
  min_steps: 0                 # the plateau rule is not applied before this step
  seeds: [0, 1, 2]             # one training per seed (an MLflow run each, tag seed); tables: mean and spread
  parallel_seeds: 3            # seeds trained at the same time, one process each (1: one after the other in the stage's process);
                               #   one-thread processes for all 3 seeds keep both cores busy until the last seed ends
                               #   (a second torch thread buys 1.0-1.5x: docs/performance.md "Threads and parallel seeds")
  threads: 1                   # torch threads per training process; null: torch's default (all cores) when serial, cores / parallel_seeds
                               #   (the thread count can change the last bits of float sums: part of what "same params" means)
  precision: auto              # auto: bf16 where the device has native bfloat16 kernels (CPU: AVX-512 BF16 or AMX), fp32 elsewhere
                               #   (recorded resolved in config.json and MLflow); bf16: forward passes under bfloat16 autocast,
                               #   float32 weights, optimiser, losses and samples (1.1-2.5x faster steps on a Zen 5 CPU, the
                               #   float32 plateau to 0-1.3 %; an error without native bf16); fp32: float32 throughout
                               #   (docs/performance.md "Precision"); a model is evaluated at the precision it was trained with
  batch_size: 64               # windows per step
  lr: 1.0e-3                   # Adam (each run's train.lr: one rule, runs below)
  lr_schedule: cosine          # cosine: one schedule for every method, tied to max_steps (pvi.train.loop.lr_factor):
  lr_warmup_steps: 50          #   a linear warm-up over these steps, then a cosine decay to
  lr_final_fraction: 0.01      #   this fraction of lr at the last step; release: each method's own
                               #   (the cVAE family's / Trajectron++'s 0.9999 per step: 0.94 of lr after 600 steps)
  grad_clip_norm: null         # max gradient L2 norm; null = no clipping
  val_n_samples: 20            # model selection: Best-of-N FDE at the last of val_horizons_s
  val_horizons_s: [1.0, 2.0, 3.0]   # selection metrics logged per validation (val/ade_1s_n20, ...)
  val_max_windows: 256         # model selection on a fixed seeded subset of this many windows; null: all

evaluate:
  n_samples: [20, 3]           # Best-of-N; max(n_samples) are drawn, smaller N use the first ones
  horizons_s: [1.0, 2.0, 3.0]  # seconds after the last observed frame
  best_of: agent               # agent: per-agent minimum | scene: Social-GAN's scene-joint minimum
  # KDE NLL (docs/results.md "KDE NLL"): a sampling pass of its own, as Trajectron++ publishes it
  nll_n_samples: 2000          # samples the KDE is fitted on per target and timestep (Trajectron++: 2000)
  nll_max_windows: 50          # on a seeded subset of this many test windows (from `seed`, the same for every run); null: all
                               #   (2000 samples cost ~100x a Best-of-20 draw: docs/results.md "KDE NLL")
  nll_batch_targets: 64        # targets per sampling batch of that pass (bounds memory: 2000 x 64 x 30 x 2 float64 = 61 MB)
  nll_log_pdf_min: -20.0       # KDE log-density clip (Trajectron++)
  nll_bandwidth_floor_m: 0.01  # the KDE kernel's smallest standard deviation: identical or collinear samples (a
                               #   deterministic model) give a 1 cm Gaussian instead of NaN (Trajectron++: NaN);
                               #   a set whose kernel is wider in every direction is unchanged (pvi.metrics.kde)
  distance_bins_m: [0, 5, 8, 12, 20, 30, 50]   # closest-approach bins of the error-vs-distance breakdown
  batch_size: 64               # windows per batch
  max_sample_rows: 2048        # (sample, agent) rows per model.sample call: the 2000-sample KDE pass draws in chunks of
                               #   2048 // agents samples (its sampling 2.3-5x faster than one call: docs/performance.md "Evaluation")
  device: cpu                  # cpu | cuda

# Transfer experiment (paper Table 4 + appendix; README "Experiments"): runs trained on nuScenes
# (train@nuscenes-<run>) evaluated on the Euro-PVI test split resampled to the nuScenes frame rate.
transfer:
  resample:                    # data/interim/europvi -> data/interim/europvi_2hz (stage resample)
    target_dt_s: 0.5           # nuScenes keyframes: 2 Hz (every 5th Euro-PVI frame)
    rel_tolerance: 0.02        # target_dt_s / dt must be a whole number to this relative precision
  extract:                     # windows of Euro-PVI @ 2 Hz: the nuScenes settings where they apply
    obs_len: 2                 # 0.5 s = 2 frames at 2 Hz: as long as Euro-PVI's own observation (0.5 s)
    pred_len: 6                # 3 s at 2 Hz (horizons are in seconds: evaluate.horizons_s)
    min_obs: 2                 # both observed frames
    stride: 1                  # 0.5 s between windows, as Euro-PVI's stride 5 at 10 Hz
  # keys of `runs`: each is trained on nuScenes (train@nuscenes-<run>) and on the Euro-PVI @ 2 Hz windows
  # themselves (train_transfer@<run>, the like-with-like reference), both evaluated on those windows;
  # cv_sampled: the parameter-free reference of the sanity rows on these windows
  runs: [tpp_pp, tpp_pppv, jbcvae_pp, jbcvae_pppv, cv_sampled]

# The paper protocol, measured beside the leak_free default (REPORT.md "leak_free vs paper protocol"): these
# runs are also trained and evaluated with `protocol: paper` (the released code's derivatives over observed +
# future positions, model selection on test) by the train_paper / evaluate_paper stages, on every dataset.
paper_protocol:
  runs: [jbcvae_pp, jbcvae_pppv]   # keys of `runs`

# Dose-response (issue 27; pvi.experiments.dose; REPORT.md "Dose-response: can the pipeline see P-V?"): the
# Euro-PVI simulator once per ego_reaction_gain of `gains` (0: the pedestrians and bicyclists ignore the ego;
# 1: the default profile; 2: stronger reactions), each simulation ingested, extracted, split, trained on and
# evaluated like Euro-PVI (dvc.yaml dose_* stages), plus the ego's counterfactual effect (the dose given).
# Empty here: its 75 trainings (3 gains x 5 learned runs x 5 seeds) are `make repro PROFILE=dose` (profiles/dose.yaml).
dose:
  gains: []                      # e.g. [0.0, 1.0, 2.0]; written as floats (the folder names: europvi_g0.0, ...)
  simulate:                      # dotted overrides of simulate.europvi for these simulations (the rest: the default profile's)
    sensors.enabled: false       # trajectories only: no camera / lidar files (no run of `runs` below reads them)
  runs: [jbcvae_pp, jbcvae_pppv, jbcvae_pppv_plan, tpp_pp, tpp_pppv, cv_sampled]   # keys of `runs`: P-P and P-P+P-V of
                                 #   each method (a further P-P+P-V run of a method, here the ego-plan oracle, is its own
                                 #   comparison with the method's P-P run), and the sanity reference of every learned run
  train: {}                      # overrides of `train` for the dose_train stages (profiles/dose.yaml: 5 seeds)
  effect:                        # the counterfactual (pvi.sim.counterfactual): the ego hidden from the agents
    sequences: 150               # the first this many sequences of each simulation (plan order: train split first)
    horizons_s: [1.0, 2.0, 3.0]
    branch_every_s: 0.5          # a counterfactual branch every this many seconds of a sequence
    radius_m: 50.0               # agents within this of the ego at the branch

# Joint training (appendix): Joint-beta-cVAE trained on nuScenes + Euro-PVI @ 2 Hz (and, for the
# reference row, on nuScenes alone with the same windows), evaluated on the nuScenes test split
# with a 1 s observation.
joint:
  extract:                     # windows of both datasets for joint training / its evaluation
    obs_len: 3                 # 1 s of observation at 2 Hz: t - 1 s, t - 0.5 s, t
    pred_len: 6                # 3 s at 2 Hz
    min_obs: 2                 # Euro-PVI tracks with 0.5 s of observation are kept (masked)
    stride: 1
  runs: [jbcvae_pp, jbcvae_pppv, cv_sampled]   # keys of `runs`; trained on each train set of dvc.yaml combine (cv_sampled: sanity reference)

# The report stage (pipeline/report.py): tables, figures and REPORT.md from the MLflow evaluate runs.
report:
  figure_dpi: 100
  claims:
    metric: fde_3s_n20           # the test/ metric every claim compares (lower is better)
    flat_max_rel_range: 0.25     # nuScenes error vs distance is "flat" when (max - min) / mean over bins <= this
    min_bin_targets: 5           # a closest-approach bin enters the claim / is "populated" with this many targets
    confidence: 0.95             # two-sided intervals of every claim and sanity row: a t interval over seeds with the
                                 #   test sequences as clusters (docs/results.md "Intervals"; analytic, no RNG)
  curves:                        # training curves from the MLflow train runs' metric history
    train_metric: train/loss
    select_metrics: [val/fde_3s_n20, test/fde_3s_n20]   # the first one the run logged (test/: protocol paper)
  kinematics:                    # Fig. 2: speed / acceleration norms of the closest-approach tracks
    examples_per_dataset: 2
    smooth_s: 0.5                # centred moving average of positions before differentiating
    spike_accel_mps2: 1.0        # a spike: a local maximum of |a| above this
    context_s: 4.0               # seconds shown before and after the closest approach
  qualitative:                   # Trajectron++ (red) vs Joint-beta-cVAE (blue) on test windows
    examples_per_dataset: 2
    n_samples: 20

# ETH/UCY leave-one-out (not a DVC stage: `python pipeline/ethucy.py --root <folder> --out <folder>`
# on a user's copy of the files; README "Experiments").  Windows: extract.ethucy; reader: ingest.ethucy.
ethucy_experiment:
  scenes: [eth, hotel, univ, zara1, zara2]   # held-out scene folders under --root
  runs: [cv, sgan_pp, tpp_pp, jbcvae_pp]     # keys of `runs`, P-P only (pv: false)
  n_samples: 20                # Best-of-20 ADE / FDE (the published tables)
  best_of: agent               # agent: per-agent minimum | scene: Social-GAN's scene-joint minimum
  frame_step_s: 0.4            # 2.5 Hz annotation: horizon = extract.ethucy.pred_len x this (4.8 s)
  # Each method's published ETH/UCY settings where they differ from its Euro-PVI / nuScenes ones,
  # merged into every run of the method (model: hyper-parameters; train: overrides of `train`).
  method_settings:
    trajectron_pp:             # StanfordASL/Trajectron-plus-plus experiments/pedestrians (process_data.py,
                               # models/<scene>_attention_radius_3/config.json)
      model: {ped_radius_m: 3.0}   # PEDESTRIAN-PEDESTRIAN attention radius (its nuScenes preprocessing: 10 m)
      train: {lr: 1.0e-3}      # learning_rate 0.001 (its nuScenes int_ee config: 0.003)
    # social_gan: none -- its released ETH/UCY models (SGAN-20VP-20) ARE the settings of models.social_gan;
    # joint_beta_cvae / cvae / sophie: no published ETH/UCY settings of their own
