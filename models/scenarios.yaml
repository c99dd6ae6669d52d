# lapclip scenarios. Each top-level key is a named scenario (`lapclip simulate --scenario NAME`);
# fields left out take the dataclass defaults of diagrams/scenario.py (and of each stage's config).
# Keys starting with "_" are shared parts for YAML anchors, not scenarios.
#
# The bench layout (all in W = the Panda base, on the table top z = 0):
#   phantom frame P at (0.55, 0, 0); gallbladder neck above P's origin, vessels along +x of P;
#   trocar (RCM): the defaults of TrocarConfig in diagrams/scenario.py (the pose's one home, set here only
#   where a bench differs), ~0.2 m from the clip targets, +z pointing down and tilted towards -x: the
#   phantoms' vessels descend ~13 deg along their course, and the tilt makes the shaft meet them nearly
#   perpendicularly (median 6 deg, max 16 deg off over 12 phantoms; the clip needs < 20 deg), where a
#   vertical shaft at x = 0.60 left 43 % of the targets beyond 15 deg;
#   camera ~1.3 m away at (1.50, 0.25, 0.95), looking at (0.60, 0, 0.04) (the bench's Zivid).
# With it, the six clip targets of the default phantoms are reachable through the trocar from
# q_home within the joint limits (tests/test_rcm_*.py and the simulate report check it).

_bench: &bench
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
  # The arm moves in wall-clock time: simulated time is paced to it (the hardware station requires it).
  simulator_config:
    target_realtime_rate: 1.0
  # drake-franka-driver's bus: LCM's default multicast group, kept on this host's network (ttl=0).
  lcm_buses:
    franka:
      lcm_url: "udpm://239.255.76.67:7667?ttl=0"
  # Slower than the simulated bench: the planner's time-optimal paths switch acceleration in one step,
  # and at 0.8 x the Panda's accelerations that is a jerk the robot's reflexes reject (franka-sim:
  # acceleration discontinuity > 5000 rad/s^3). At these margins (0.43 rad/s, 1.5 rad/s^2) the path
  # stays inside the driver's shaping budget (0.2 x the robot's limits), which then only smooths.
  planner:
    retract_depth_m: 0.12
    velocity_margin: 0.2
    acceleration_margin: 0.1
  hardware:
    lcm_bus: franka
    # drake-franka-driver's contract; the fields left out are LcmContract's (systems/hardware/contract.py):
    # PANDA_STATUS / PANDA_COMMAND, position mode, 0.1 s status timeout and command expiry, 1 ms commands.
    contract:
      model: panda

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
  simulator_config:
    integration_scheme: runge_kutta3
    max_step_size: 0.1
    accuracy: 0.0001
    use_error_control: true
    start_time: 0.0
    target_realtime_rate: 0.0
    publish_every_time_step: false
  plant_config:
    time_step: 0.001
    discrete_contact_approximation: lagged
    use_sampled_output_ports: false
  lcm_buses:
    default:
      lcm_url: "memq://"
    meldis:
      lcm_url: "memq://null"
  visualization:
    lcm_bus: meldis
    publish_period: 0.015625
    publish_illustration: true
    publish_proximity: false
    publish_contacts: false
    publish_inertia: false
    enable_meshcat_creation: false
  robot:
    q_home: [-0.50565, 0.61187, 0.36214, -1.27421, 1.31734, 1.43095, 1.51158]
    kp: 22500.0
    ki: 0.0
    kd: 300.0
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
    lcm_bus: default
    contract:
      status_channel: PANDA_STATUS
      command_channel: PANDA_COMMAND
      control_mode: position
      model: fr3
      status_timeout_s: 0.05
      command_expiry_s: 0.1
      command_period_s: 0.001
    camera: folder
    cloud_dir: ""
