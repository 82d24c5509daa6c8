# Default parameters of the LK-MRL node suite, in the ROS 2 parameter-file
# format (`--params-file config/nodes.yaml`, also usable with
# `ros2 run ... --ros-args --params-file`). Every tunable of the three nodes
# is listed with its default; override single values with `-p name:=value`
# (nested names are dotted: `-p cola.alpha:=0.002`). Unknown names are an
# error. `lkmrl-<node> --print-params` prints the effective set.
#
# Model paths are stems (or either file) of the `.safetensors` + `.json`
# pairs the trainer writes; relative paths are relative to the working
# directory (the launch scripts run from the repository root).

# Shared by every node.
/**:
  ros__parameters:
    # History depth (KEEP_LAST) of every topic; QoS is RELIABLE + VOLATILE.
    qos_depth: 10
    # Scenario YAML in the sim crate's format; empty = the SPEC defaults.
    scenario_file: ""
    # A protocol run (docs/protocol.md): a car test speed of scenario_file's
    # `test:` section, km/h; every node then uses the scene of that speed
    # (the scene lkmrl-train protocol drives). 0 = not a protocol run.
    test_speed_kmh: 0.0

simulator:
  ros__parameters:
    # lockstep: publish step t, wait for the command of step t;
    # realtime: step at rate_hz holding the latest command for the steps it
    # covers (hold_steps), then its plan_action (docs/safety.md).
    mode: lockstep
    # Episodes to run (0 = until stopped).
    episodes: 32
    # level0_type1 | level0_type2 | level0_type3 | level1 | mix
    pedestrian_model: mix
    # What `mix` chooses from, and how: cycle (episode k -> k mod n) | random.
    mix_models: [level0_type1, level0_type2, level0_type3, level1]
    mix_order: cycle
    # Episode k is seeded derive_seed(seed, k).
    seed: 0
    # Real-time step rate (dt = 0.05 s -> 20 Hz).
    rate_hz: 20.0
    # Lock-step: wait this long for the command of a step, then count a
    # missed deadline and apply default_action.
    step_timeout_ms: 200
    # brake | cruise | accelerate
    default_action: brake
    # Loaded only when an episode uses the level-1 pedestrian.
    level1_pedestrian_model: models/level1_pedestrian
    # Before the first episode: wait for this many observation subscribers
    # (inference + policy) and, in lock-step, a control_command publisher.
    wait_for_subscribers: 2
    wait_for_command_publisher: true
    # Give up waiting after this long (0 = forever).
    start_timeout_s: 60.0
    # Settling pause after the peers matched.
    start_delay_ms: 500
    # Pause between episodes.
    episode_gap_ms: 0
    # A RUNNING episode_status every this many steps (0 = start/end only).
    status_period_steps: 20
    # Write the end-of-run summary as JSON (same as --summary-json); "" = no.
    summary_json: ""
    # After the last episode, keep reading late beliefs/commands this long.
    final_drain_ms: 300
    # Keep the writers alive this long before exiting, so reliable readers
    # receive the final episode_status.
    shutdown_linger_ms: 500
    # After the summary, wait for the next /diagnostics report of the
    # inference and policy nodes and print it (run_demo.sh turns this on).
    print_peer_diagnostics: false
    # The 1 Hz /diagnostics report (diagnostic_msgs/DiagnosticArray): status
    # names "lkmrl_simulator: episodes" and "...: deadlines" (WARN when a
    # deadline was missed in the period).
    diagnostics:
      # Seconds between two reports.
      period_s: 1.0
      # hardware_id of every status; "" = the node's name (/lkmrl/simulator).
      hardware_id: ""

inference:
  ros__parameters:
    # Hypotheses of the belief, in message order (level1 needs its model).
    hypotheses: [level0_type1, level0_type2, level0_type3, level1]
    level1_pedestrian_model: models/level1_pedestrian
    # Switching prior epsilon: mix(b) = (1 - eps) b + eps / |H|.
    switching_prior: 0.01
    # Smallest probability any hypothesis keeps.
    floor: 0.0001
    # Scenes (the `scene` topic): one belief per pedestrian track, published
    # on `pedestrian_beliefs`. A track gets a belief (at the prior) the
    # first step it is seen, is updated every step it is seen, kept
    # unchanged while unseen, and dropped once unseen for more than
    # keep_unseen_steps (seen again later, it starts from the prior). At
    # most max_tracks tracks (1..256) have a belief at once: a pedestrian
    # beyond them gets none (counted, WARN on /diagnostics "tracks"; the
    # policy decides on the uniform prior for it, the shield sees it).
    tracks:
      max_tracks: 16
      keep_unseen_steps: 40
    # Managed (lifecycle) node: true = configure + activate at start (a
    # missing model then exits with code 1); false = start unconfigured and
    # wait for lifecycle_msgs change_state (ros2 lifecycle set ... configure).
    autostart: true
    # /diagnostics: "lkmrl_inference: lifecycle" (ERROR unless active),
    # "...: models" (sha256 of the loaded files; ERROR on a failed
    # configure), "...: belief" (WARN on invalid observations), "...: tracks"
    # (WARN when pedestrians got no belief beyond tracks.max_tracks, or
    # scenes were invalid).
    diagnostics:
      period_s: 1.0
      hardware_id: ""

policy:
  ros__parameters:
    # network: the learned base_policy_model (with COLA if cola.enabled);
    # rule: the rule car (rule.target_speed within the braking envelope);
    # autoware: the Autoware-style crosswalk car (autoware.target_speed).
    # In a protocol run (test_speed_kmh > 0) both scripted cars hold the
    # test speed instead of their target_speed.
    base_policy: network
    # Base car policy model: models/level1_car (level-1) or models/level2_car
    # (then use cola.gradient_buffer models/cola_buffer_level2.safetensors).
    base_policy_model: models/level1_car
    # sample (as trained) | greedy
    action_selection: sample
    # Scenes of several pedestrians (the network sees each as the paper's
    # pedestrian): most_critical (the proposal for the pedestrian with the
    # smallest time to conflict; chosen on the validation seeds,
    # docs/results/scenes.md) | most_restrictive (each one's proposal drawn,
    # the most cautious wins). COLA adapts to the most critical pedestrian's
    # belief either way; the shield judges the whole scene.
    combination: most_critical
    # Action sampling: episode k uses derive_seed(seed, k).
    seed: 0
    # Belief hypotheses COLA weighs (matched by name in the belief
    # messages); the fallback prior is uniform over them.
    hypotheses: [level0_type1, level0_type2, level0_type3, level1]
    # A belief older than this, or more than max_belief_lag_steps behind the
    # observation, or for another episode, is stale: the policy uses the
    # uniform prior (warned once per episode) and keeps commanding.
    belief_timeout_ms: 250
    max_belief_lag_steps: 10
    # Wait at most this long for the belief of the observation's own step
    # before deciding (0 = decide on the latest belief at once).
    belief_wait_ms: 5
    # Managed (lifecycle) node: true = configure + activate at start (a
    # missing model then exits with code 1); false = start unconfigured and
    # wait for lifecycle_msgs change_state. Not active = no commands.
    autostart: true
    cola:
      # COLA online adaptation on/off (off = the base policy as trained).
      enabled: true
      # theta <- theta - (alpha / D) * sum of D drawn gradients, every L steps.
      # 0.001 was chosen on the validation seeds for the level-1 and the
      # level-2 car (docs/results/mode1.md, mode2.md), the paper's value.
      alpha: 0.001
      # L (must equal the gradient buffer's window length).
      window_length: 10
      # D
      draws: 200
      # belief (draw types from the belief) | argmax_votes (paper variant).
      mix_rule: belief
      # Gradient draws: episode k uses derive_seed(seed, k).
      seed: 0
      gradient_buffer: models/cola_buffer.safetensors
    # The runtime safety shield (docs/safety.md): every command passes it.
    safety:
      # Off only for comparisons: nothing then stops the policy from
      # driving into a pedestrian (a warning says so at start-up).
      enabled: true
      # Steps until a command is surely applied (1 = the next step, as in
      # lock-step); 2 covers a vehicle that may apply a command one step late.
      latency_steps: 1
      # Extra clearance around the crossing zone and the lane band, m.
      margin_m: 0.05
      # Slack of the pedestrian-bounds check (m/s for speeds, m for positions);
      # raise it for noisy perception.
      tolerance: 0.001
      # A pedestrian hidden behind an occluder may step out at up to this
      # speed (km/h; Euro NCAP's running adult: 8): the shield keeps room to
      # stop for such a "phantom" at every occluded edge.
      phantom_speed_kmh: 8.0
      # Smallest radius of a hidden pedestrian (m; a child): the first line
      # past an occluder's end on which one can step out.
      phantom_min_radius_m: 0.2
    # The scene and the decision as a visualization_msgs/MarkerArray on
    # /lkmrl/markers for RViz and Foxglove (docs/visualization.md), built on
    # each decided scene, at most one per period_ms.
    markers:
      enabled: true
      period_ms: 100
    # The rule car (base_policy: rule).
    rule:
      # Speed it drives at when the envelope lets it, m/s.
      target_speed: 13.9
      # Margin of its own braking envelope, m.
      margin_m: 0.05
    # The Autoware-style car (base_policy: autoware; its other settings are
    # the named constants of sim/src/autoware_car.rs, docs/protocol.md).
    autoware:
      # Speed when nothing is in the way (the map's speed limit), m/s.
      target_speed: 13.9
    # /diagnostics (docs/nodes.md lists every status and key): lifecycle,
    # models, belief, safety shield, deadlines, decision latency, cola.
    diagnostics:
      # Seconds between two reports.
      period_s: 1.0
      # hardware_id of every status; "" = the node's name (/lkmrl/policy).
      hardware_id: ""
      # WARN "belief" when, in a period with decisions, the newest belief was
      # older than this at the last decision, or any decision used the
      # uniform fallback prior.
      belief_stale_warn_ms: 250
      # A decision (observation in -> command out) slower than this is a
      # missed deadline: WARN "deadlines". 50 ms = one step at 20 Hz.
      deadline_ms: 50.0
      # WARN "decision latency" when the period's p99 exceeds this.
      latency_p99_warn_ms: 10.0
