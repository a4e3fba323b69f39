# POGEMA's one-shot rules (issue 33, docs/env.md "Goal rules: load and stay"): no loading, an
# agent keeps its goal and may be pushed off it, the episode succeeds when every agent stands on
# its goal at once, 128 steps. The crowd policy fine-tuned under them, with returns that end on
# the goal (docs/learning.md "One-shot stay"): without the cut the targets bootstrap from the
# crowd net's untrained values on the goal (Q_e(stop) -38 there) and the policy collapses.
#   poaql train --config configs/mapf.yaml --init checkpoints/poaql-crowd --workers 1
# The maps are not POGEMA's evaluation maps (those are held out): the generated warehouse, a
# MovingAI maze, room and random map and random grids, 16 to 128 agents per episode.
base: crowd.yaml
name: mapf
env:
  goal_rule: stay
  tasks: one_shot
  max_steps: 128
  num_agents: 128
  pibt_lead: true
  pibt_swap: true
  instances:
    - {weight: 2, map_file: configs/maps/warehouse-6-4-2x6-2-2.map, agents: [32, 128]}
    - {weight: 1, map_file: "movingai:maze-32-32-2.map", agents: [16, 64]}
    - {weight: 1, map_file: "movingai:room-32-32-4.map", agents: [16, 96]}
    - {weight: 1, map_file: "movingai:random-32-32-20.map", agents: [32, 128]}
    - {weight: 1, size: [20, 32], density: [0.1, 0.3], agents: [16, 96]}
train:
  returns_end_on_goal: true
  max_minutes: 40
  eval_every: 4096
  eval_episodes: 8
  checkpoint_every: 4096
