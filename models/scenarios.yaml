# lapclip scenarios. Each top-level key is a named scenario (`lapclip simulate --scenario NAME`);
# fields left out take the dataclass defaults of diagrams/scenario.py (and of each stage's config).
# Keys starting with "_" are shared parts for YAML anchors, not scenarios.
#
# The bench layout (all in W = the Panda base, on the table top z = 0):
#   phantom frame P at (0.55, 0, 0); gallbladder neck above P's origin, vessels along +x of P;
#   trocar (RCM) at (0.64, 0, 0.24), +z pointing down and 12.7 deg towards -x, ~0.2 m from the clip
#   targets: the phantoms' vessels descend ~13 deg along their course, and this tilt makes the shaft
#   meet them nearly perpendicularly (median 6 deg, max 16 deg off over 12 phantoms; the clip needs
#   < 20 deg), where a vertical shaft at x = 0.60 left 43 % of the targets beyond 15 deg;
#   camera ~1.3 m away at (1.50, 0.25, 0.95), looking at (0.60, 0, 0.04) (the bench's Zivid).
# With it, the six clip targets of the default phantoms are reachable through the trocar from
# q_home within the joint limits (tests/test_rcm_*.py and the simulate report check it).

_bench: &bench
  trocar:
    position: [0.64, 0.0, 0.24]
    rpy_deg: [180.0, 12.7, 0.0]
  phantom:
    kind: phantom
    seed: 0
    position: [0.55, 0.0, 0.0]
    rpy_deg: [0.0, 0.0, 0.0]
  camera:
    position: [1.50, 0.25, 0.95]
    look_at: [0.60, 0.0, 0.04]
    # Half the Zivid's resolution: ~1 mm pixel footprint at 1.3 m, well below the 3 mm voxel grid,
    # and a quarter of the rendering and noise cost.
    render_scale: 0.5
  planner:
    # Retract to 12 cm inside the trocar (6-8 cm back from the targets): clear of the tissue, and a
    # path the wrist can follow without leaving the arm's current configuration branch.
    retract_depth_m: 0.12

# Everything at its default value.
Defaults: {}

# The main job: the whole procedure in simulation on the embedded default phantom.
Sim:
  <<: *bench
  simulation_duration: 600.0

# The real arm through drake-franka-driver (LCM); same diagram, the station swapped.
Hardware:
  <<: *bench
  station: hardware
  # Slower than the simulated bench: the planner's time-optimal paths switch acceleration in one step,
  # and at 0.8 x the Panda's accelerations that is a jerk the robot's reflexes reject (franka-sim:
  # acceleration discontinuity > 5000 rad/s^3). At these margins (0.43 rad/s, 1.5 rad/s^2) the path
  # stays inside the driver's shaping budget (0.2 x the robot's limits), which then only smooths.
  planner:
    retract_depth_m: 0.12
    velocity_margin: 0.2
    acceleration_margin: 0.1
  hardware:
    lcm_url: "udpm://239.255.76.67:7667?ttl=0"
    status_channel: PANDA_STATUS
    command_channel: PANDA_COMMAND
    status_timeout_s: 0.1

# A short run for tests: one clip.
OneClip:
  <<: *bench
  operator:
    kind: scripted
    max_clips: 1

# Sets (nearly) every field once, so the schema is exercised by the tests.
OneOfEverything:
  <<: *bench
  random_seed: 7
  station: sim
  simulation_duration: 45.0
  time_step: 0.001
  robot:
    q_home: [-0.50565, 0.61187, 0.36214, -1.27421, 1.31734, 1.43095, 1.51158]
    kp: 100.0
    ki: 1.0
    kd: 20.0
  phantom:
    kind: synthetic
    seed: 3
    directory: ""
    position: [0.55, 0.0, 0.0]
    rpy_deg: [0.0, 0.0, 5.0]
  operator:
    kind: scripted
    order: ["cystic_artery:0", "cystic_duct:2"]
    adjustments:
      - {vessel: cystic_duct, index: 2, shift_m: -0.002}
    max_reacquisitions: 2
    max_clips: 2
    review_time_s: 0.1
  hardware:
    lcm_url: "memq://"
    status_channel: PANDA_STATUS
    command_channel: PANDA_COMMAND
    status_timeout_s: 0.05
