# lkmrl-train: the whole level-k hierarchy (`lkmrl-train all`), one seed.
# Every A3C field is documented in trainer/src/a3c.rs (A3cConfig) and
# docs/training.md; omitted fields take the defaults there. The choices
# below were made on validation seeds (docs/training.md, ablation table).
seed: 1
# scenario: scenario.yaml   # optional; default = SPEC section 2 values

# Level-1 pedestrian vs the level-0 car (pedestrian reward).
pedestrian:
  workers: 2
  envs_per_worker: 64
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.01
  entropy_final: 0.0
  entropy_anneal_steps: 20000000
  # Pedestrian rewards are small (0.1/m, -0.01/step): unscaled, or the
  # entropy bonus dominates and the policy stays uniform.
  reward_scale: 1.0
  max_grad_norm: 5.0
  lr_schedule: [1.0e-3, 3.0e-4, 1.0e-4]
  max_episodes: 100000000
  max_env_steps: 20000000
  plateau: {window: 20000, min_episodes: 60000, patience: 3, min_improvement: 0.02, stop_at_final_plateau: false}
  log_every: 10000
  checkpoint_every: 50000

# Level-1 car = the vanilla A3C baseline, vs level-0 types 1-3 (one per
# episode), with the safety shield in the loop (ablation row 13).
car:
  workers: 2
  envs_per_worker: 64
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.01
  entropy_final: 0.0
  entropy_anneal_steps: 60000000
  # Car returns span -50..+10: scaled by 0.1 (value targets ~unit scale).
  reward_scale: 0.1
  max_grad_norm: 5.0
  lr_schedule: [1.0e-3, 3.0e-4, 1.0e-4]
  max_episodes: 100000000
  max_env_steps: 60000000
  plateau: {window: 20000, min_episodes: 60000, patience: 3, min_improvement: 0.05, stop_at_final_plateau: false}
  log_every: 5000
  checkpoint_every: 50000
  shield: {latency_steps: 1, margin_m: 0.05, tolerance: 0.001}
  # The shield is part of the environment: the policy learns from the
  # action it proposed (ablation rows 08-14).
  shield_credit: proposed

# Level-2 car: level-1 car fine-tuned 1000 episodes at lr 1e-4 vs level-1
# pedestrians (SPEC section 3). The same settings and seed, against the
# level-0 mixture instead, make the control model level2_control_car.
level2:
  workers: 2
  envs_per_worker: 4
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.0
  # Same reward scale as the level-1 car stage (its critic is reused).
  reward_scale: 0.1
  max_grad_norm: 5.0
  lr_schedule: [1.0e-4]
  carry_optimizer_state: false
  max_episodes: 1000
  plateau: {stop_at_final_plateau: false}
  log_every: 100
  checkpoint_every: 0
  shield: {latency_steps: 1, margin_m: 0.05, tolerance: 0.001}
  shield_credit: proposed

# COLA gradient buffers of the level-1 and level-2 cars, per hypothesis, in
# mean form (trainer/src/buffer.rs): 1000 episodes each, as the paper.
buffer:
  episodes: 1000
  window: 10
  max_windows: 60
  f16: false
  entropy_coef: 0.0   # the objective J has no entropy term
  clip_norm: 0.0      # no clipping
