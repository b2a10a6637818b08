# ArmTrack: the default simulated three-camera rig (what `make demo` runs).
# Units: metres, radians, seconds, pixels (px) and grey levels (dn) as the names say.
# Every field is optional unless marked; defaults shown. Validated on load: an error names
# this file, the field path and what was expected.

# rig: rig.yaml          # calibrated rig (conventions.md). Omitted here: the simulator's true rig.
# scene_file: scene.json # tags and joints as in a data set's scene.json. Omitted: taken from `sim`.

detector:                # pupil-apriltags, one detector per camera worker
  family: tag36h11
  nthreads: 1            # threads inside one detector (workers already run one per camera)
  quad_decimate: 2.0     # quad search on a 2x-decimated image; edges refined at full resolution
  quad_sigma: 0.0
  refine_edges: true     # needed for sub-pixel corners at quad_decimate > 1
  decode_sharpening: 1.0  # sharpens the decoded bits only (corners unchanged): dim, blurred tags keep their margins
  adaptive_margin: true  # the margin threshold scales down with a dim tag's contrast (to 0.3x at most)
  research: true         # a wanted tag missing where predicted is searched for again there (weak-tag settings)
  max_hamming: 0         # bit errors accepted when decoding
  min_decision_margin: 20.0  # weaker detections are rejected
  subpixel_refine: false # cv2.cornerSubPix on the corners (measured: no gain, see benchmarks/results.md)
  subpixel_window_px: 3

fusion:
  method: nview          # nview (ours) | pairwise_centroid (the paper's)
  gate_px: 3.0           # a view reprojecting worse than this is gated out (nview)
  min_ray_angle_deg: 2.0 # camera pairs whose rays meet at a smaller angle are degenerate
  max_position_sigma_m: 0.05  # estimates less certain than this are not reported
  use_corners: true      # nview fits the tag square (4 corners) rather than the centre alone
  allow_mono: true       # one view left: monocular PnP from the tag size, flagged "mono"
  pixel_sigma_px: 0.3    # pixel noise the reported covariances assume at least
  calibration_check_px: 0.15 # camera pairs disagreeing by more (median px, and > 4x the best pair) flag a camera
  compiled: true         # nview (gate chi2, corners) as one compiled call per frame set; false: the numpy path

sync:                    # free-running cameras: every camera's tags brought to each output instant
  mode: interpolate      # interpolate between each camera's frames (live: up to one frame period later)
                         # | predict (extrapolate from the last two frames: no wait, less accurate)
  reference_camera: null # whose frames are the output instants; default the first camera
  output_rate_hz: null   # or a fixed output rate (Hz)
  max_gap_s: null        # frames further apart around an instant leave it; default 1.5 frame periods
  timeout_s: 0.1         # live: how long to wait for a late camera before fusing without it

live:
  camera_workers: process  # each camera's capture + detection in its own process | thread (one process)

server:
  host: 127.0.0.1        # 0.0.0.0 exposes the API to the network: set a token
  port: 8000
  token: null            # bearer token for every endpoint; env ARMTRACK_TOKEN overrides
  history_s: 60.0        # per-joint history kept for /v1/joints/{name}/history
  cors_origins: []       # allowed browser origins; none by default
  process: true          # the REST/WebSocket server in a process of its own, off the tracking loop

sim:
  seed: 0
  fps: 30.0
  frames: 120            # frame sets in one pass of the trajectory (the live demo loops)
  image_size: [1280, 720]
  tag_family: tag36h11
  cameras:               # name, optical centre, the point it looks at, intrinsics, distortion, clock
    - {name: cam0, position_m: [1.05, -0.85, 0.95], phase_s: 0.0, timestamp_jitter_s: 0.0005, line_delay_s: 2.9e-5}
    - {name: cam1, position_m: [0.0, -1.3, 1.2], fx_px: 1100.0, fy_px: 1100.0, cx_px: 645.0, cy_px: 355.0,
       phase_s: 0.011, timestamp_jitter_s: 0.0005, line_delay_s: 3.5e-5}
    - {name: cam2, position_m: [-1.2, -1.0, 0.85], distortion: [-0.1, 0.04, -0.0003, 0.0005, 0.0],
       phase_s: 0.022, timestamp_jitter_s: 0.0005, line_delay_s: 4.1e-5}
  # defaults of each camera: look_at_m [0.0, 0.25, 0.2], fx_px = fy_px = 1050, principal point
  # at the image centre, distortion [-0.12, 0.06, 0.0004, -0.0003, 0.0] (k1 k2 p1 p2 k3).
  # Clock: free-running like real USB cameras: frame k exposed at phase_s + k / fps (fps: default
  # sim.fps), reported with timestamp_jitter_s of noise and time_offset_s late (unknown to the
  # tracker; `armtrack calibrate --dataset` estimates it). All zero: triggered together.
  # Rolling shutter, like most USB webcams: line_delay_s, seconds from one row's exposure to the
  # next (x 720 rows: readouts of 21, 25 and 30 ms); its timestamps are row 0's; 0 or absent: a
  # global shutter. The true rig (sim's) has them; `calibrate --dataset` estimates them.
  world_tags:            # id 0 is the world origin; the others are anchors with known poses
    - {id: 0, size_m: 0.2}
    - {id: 10, size_m: 0.12, T_world_tag: [[1, 0, 0, 0.38], [0, 1, 0, -0.05], [0, 0, 1, 0], [0, 0, 0, 1]]}
    - {id: 11, size_m: 0.12, T_world_tag: [[1, 0, 0, -0.38], [0, 1, 0, -0.05], [0, 0, 1, 0], [0, 0, 0, 1]]}
  joints:                # one tag per joint, in arm order (size = black square edge)
    - {name: joint1, tag_id: 1, size_m: 0.06}
    - {name: joint2, tag_id: 2, size_m: 0.06}
    - {name: joint3, tag_id: 3, size_m: 0.06}
  arm:
    base_m: [0.0, 0.35, 0.0]
    base_height_m: 0.18
    link_lengths_m: [0.16, 0.14, 0.12]
    joint_min_rad: [-0.5, -0.3, -0.2, -0.3]   # base yaw, shoulder, elbow, wrist
    joint_max_rad: [0.5, 0.5, 0.9, 0.6]
    tag_tilt_rad: 0.45   # tags face the cameras, tilted up from vertical
    rigid_tags: false    # true: tags fixed on their links, as a URDF describes them (data sets then get
                         # arm/arm.urdf, the mounts in scene.json's arm block, gt_joints.csv; see README, The arm)
  n_hold_poses: 3        # fixed poses the arm holds (the paper's truth points)
  hold_frames: 15
  move_frames: 25        # frames of smooth swing between holds (fewer: faster; 25 -> wrist up to 0.7 m/s)
  noise_sigma_dn: 2.0    # Gaussian sensor noise, grey levels
  blur_sigma_px: 0.6     # optical blur, Gaussian sigma
  light_level: 1.0       # scene brightness, fraction of full light (poor light: 0.45, with noise 6, blur 1.0)
  shutter_s: 0.0         # exposure time; > 0 renders motion blur (poor light: 0.0167, a 1/60 s shutter)
  supersample: 4         # anti-aliasing factor of the renderer
  table_size_m: 1.2
  occlusions: []         # e.g. [{camera: cam2, tag_id: 3, distance_m: 0.4, size_m: 0.11, start_s: 0.0, end_s: null}]
  board: {type: chessboard, squares_x: 12, squares_y: 9, square_m: 0.03}  # squares as printed
  calib_views: 20        # board views rendered per camera into calib/<camera>/
