# lkmrl-train: the whole level-k hierarchy (`lkmrl-train all`).
# Every A3C field is documented in trainer/src/a3c.rs (A3cConfig) and
# docs/training.md; omitted fields take the defaults there.
seed: 1
# scenario: scenario.yaml   # optional; default = SPEC section 2 values

# Level-1 pedestrian vs the level-0 car (pedestrian reward).
pedestrian:
  workers: 2
  envs_per_worker: 4
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.01
  # Pedestrian rewards are small (0.1/m, -0.01/step): unscaled, or the
  # entropy bonus dominates and the policy stays uniform.
  reward_scale: 1.0
  max_grad_norm: 5.0
  lr_schedule: [1.0e-4, 1.0e-5, 1.0e-6]
  max_episodes: 100000
  plateau: {window: 5000, min_episodes: 50000, patience: 3, min_improvement: 0.02, stop_at_final_plateau: true}
  log_every: 2000
  checkpoint_every: 20000

# Level-1 car = the vanilla A3C baseline, vs level-0 types 1-3 (one per episode).
car:
  workers: 2
  envs_per_worker: 4
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.01
  # Car returns span -50..+10: scaled by 0.1 (value targets ~unit scale).
  reward_scale: 0.1
  max_grad_norm: 5.0
  lr_schedule: [1.0e-4, 1.0e-5, 1.0e-6]
  max_episodes: 1000000
  max_env_steps: 90000000
  plateau: {window: 10000, min_episodes: 120000, patience: 3, min_improvement: 0.1, stop_at_final_plateau: true}
  log_every: 2000
  checkpoint_every: 20000

# Level-2 car: level-1 car fine-tuned 1000 episodes at lr 1e-4 vs level-1 pedestrians.
# The same settings and seed, against the level-0 mixture instead, make the
# control model level2_control_car (see docs/results/mode2.md).
level2:
  workers: 2
  envs_per_worker: 4
  n_steps: 10
  gamma: 0.99
  # No entropy bonus in the fine-tune: with 0.01 at lr 1e-4 the fine-tuned
  # car ended at 0.1-5.5 % collisions depending on the seed (docs/results/mode2.md).
  entropy_coef: 0.0
  # Same reward scale as the level-1 car stage (its critic is reused).
  reward_scale: 0.1
  max_grad_norm: 5.0
  lr_schedule: [1.0e-4]
  # Fresh Adam moments; carrying the level-1 car's over (level1_car.optim.json)
  # did not help in the trials of docs/results/mode2.md.
  carry_optimizer_state: false
  max_episodes: 1000
  plateau: {stop_at_final_plateau: false}
  log_every: 100
  checkpoint_every: 0

# COLA gradient buffer of the level-1 car, per hypothesis (shipped: a few MB).
# Stored gradient = d/dθ of the window's policy-gradient loss summed over its
# L steps on unscaled rewards (trainer/src/buffer.rs), so α is in the
# paper's units.
buffer:
  episodes: 6
  window: 10
  max_windows: 40
  f16: true
  entropy_coef: 0.0   # the objective J has no entropy term
  clip_norm: 0.0      # no clipping
