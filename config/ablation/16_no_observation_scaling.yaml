# Ablation row: row 13 without observation scaling (raw observations into the network) (docs/training.md, launch_scripts/ablation.sh).
seed: 1
car:
  workers: 2
  envs_per_worker: 64
  n_steps: 10
  gamma: 0.99
  entropy_coef: 0.01
  entropy_final: 0.0
  entropy_anneal_steps: 60000000
  reward_scale: 0.1
  normalize_observations: false
  max_grad_norm: 5.0
  lr_schedule: [1.0e-3, 3.0e-4, 1.0e-4]
  max_episodes: 100000000
  max_env_steps: 60000000
  plateau: {window: 20000, min_episodes: 60000, patience: 3, min_improvement: 0.05, stop_at_final_plateau: false}
  log_every: 5000
  checkpoint_every: 0
  shield: {latency_steps: 1, margin_m: 0.05, tolerance: 0.001}
  shield_credit: proposed

