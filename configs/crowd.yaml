# Crowds (issue 19): the cost-to-go POAQL fine-tuned in crowds. Start it from the shipped
# cost-to-go checkpoint:
#   poaql train --config configs/crowd.yaml --init checkpoints/poaql-ctg --workers 2
# Every source holds 64 agents (the batched env has one agent count per run): about 10 % of
# the free cells of the MovingAI 32 x 32 maps and up to 25 % of a dense 20 x 20 random grid,
# all in a 32 x 32 canvas. The subteam value sums the nearest 4 neighbours only
# (env.max_neighbors: 4): with every neighbour in view the sum leaves the range training saw
# and the policy freezes in crowds (docs/crowds.md). Conflicts are resolved by the PIBT
# shield (env.conflict_mode: pibt, docs/env.md), the resolver the policy is evaluated under
# in crowds, so its values are learned for the moves PIBT executes. Epsilon starts low: the
# weights already navigate; exploration is for the crowd.
base: ctg.yaml
name: crowd
env:
  num_agents: 64
  max_neighbors: 4
  conflict_mode: pibt
  instances:
    - {weight: 3, size: [20, 32], density: [0.1, 0.3]}
    - {weight: 1, map_file: "movingai:maze-32-32-2.map"}
    - {weight: 1, map_file: "movingai:room-32-32-4.map"}
    - {weight: 1, map_file: "movingai:random-32-32-20.map"}
train:
  # A gentle fine-tune: at lr 1e-4 and epsilon 0.2 the loss rose from 15 to 24 in 67k env
  # steps and the periodic evaluation fell below the starting weights' (docs/crowds.md).
  lr: 3.0e-5
  epsilon_start: 0.05
  epsilon_decay: 1.0e-6
  learning_starts: 5000
  max_minutes: 35
  eval_every: 10000
  eval_episodes: 20
  checkpoint_every: 10000
