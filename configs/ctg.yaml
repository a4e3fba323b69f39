# Beyond the paper: POAQL with the cost-to-go heuristic (BFS distance on the obstacle map
# instead of Manhattan), trained on a mix of random grids and real MovingAI maps so that it
# learns detours (rooms, mazes, dense maps). `make train-local CONFIG=configs/ctg.yaml`.
# The batched env has one grid and one agent count: every source is embedded in a 32 x 32
# canvas (walls around the smaller grids) with 16 agents, and episodes last 10 x 32 = 320
# steps. den312d (65 x 81) is left out of training and kept for evaluation only.
base: local.yaml
name: ctg
env:
  num_agents: 16
  instances:
    - {weight: 4, size: [10, 20], density: [0.1, 0.3]}
    - {weight: 1, map_file: "movingai:maze-32-32-2.map"}
    - {weight: 1, map_file: "movingai:room-32-32-4.map"}
    - {weight: 1, map_file: "movingai:random-32-32-20.map"}
model: {heuristic: cost_to_go}
train:
  method: poaql
  max_minutes: 70
  total_env_steps: 1000000000
  quality_target: none
  eval_episodes: 50
runtime:
  workers: 2
