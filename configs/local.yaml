# The paper's training case (10x10, density 0.2, 10 agents; a new random instance each
# episode) with its Table I hyper-parameters: T = 3, gamma = 1, Adam lr 1e-4, batch 64,
# epsilon 0.8 -> 0 at 1e-5 per env step. Sizes the paper leaves open are our defaults.
name: local
env: {height: 10, width: 10, density: 0.2, num_agents: 10}
train:
  method: poaql
  n_step: 3
  gamma: 1.0
  lr: 1.0e-4
  batch_size: 64
  epsilon_start: 0.8
  epsilon_end: 0.0
  epsilon_decay: 1.0e-5
  target_update: 1000
  replay_capacity: 200000
  learning_starts: 2000
  num_envs: 8
  total_env_steps: 2000000
  eval_every: 20000
  eval_episodes: 100
  checkpoint_every: 20000
  log_every: 4000
runtime:
  workers: 2
