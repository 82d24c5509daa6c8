# A tiny lkmrl-train configuration for the cluster tests (tests/test_cluster.py):
# the whole hierarchy in seconds, one A3C worker per stage (bit-for-bit
# reproducible), checkpoints every few episodes so a killed task resumes.
seed: 1
pedestrian:
  workers: 1
  envs_per_worker: 2
  lr_schedule: [1.0e-3]
  reward_scale: 1.0
  max_episodes: 100000
  max_env_steps: 3000
  log_every: 20
  checkpoint_every: 10
car:
  workers: 1
  envs_per_worker: 2
  lr_schedule: [1.0e-3]
  max_episodes: 100000
  max_env_steps: 3000
  log_every: 20
  checkpoint_every: 10
  shield: {latency_steps: 1, margin_m: 0.05, tolerance: 0.001}
  shield_credit: proposed
level2:
  workers: 1
  envs_per_worker: 2
  lr_schedule: [1.0e-4]
  max_episodes: 10
  log_every: 5
  checkpoint_every: 0
  plateau: {stop_at_final_plateau: false}
  shield: {latency_steps: 1, margin_m: 0.05, tolerance: 0.001}
  shield_credit: proposed
buffer:
  episodes: 4
  window: 10
  max_windows: 20
