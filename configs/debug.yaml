# Seconds: a tiny case to check that everything runs end to end.
name: debug
env: {height: 6, width: 6, density: 0.1, num_agents: 3}
train:
  num_envs: 4
  chunk_steps: 8
  replay_capacity: 5000
  learning_starts: 200
  total_env_steps: 2000
  eval_every: 1000
  eval_episodes: 10
  checkpoint_every: 1000
  log_every: 500
  epsilon_decay: 4.0e-4
  target_update: 100
