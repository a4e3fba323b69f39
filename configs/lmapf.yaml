# POGEMA's lifelong rules (issue 33, docs/env.md "Goal rules: load and stay"): no loading, an
# agent gets its next goal on arrival, throughput is arrivals per step, 256 steps. The crowd
# policy fine-tuned under them; an agent's returns end with its task as under lifelong `load`
# (docs/learning.md "Lifelong tasks"). The random grids are drawn like POGEMA's random suite
# (17-21 cells a side, 10-30 % obstacles) but are not its evaluation maps (those are held out).
#   poaql train --config configs/lmapf.yaml --init checkpoints/poaql-crowd --workers 1
base: crowd.yaml
name: lmapf
env:
  goal_rule: stay
  tasks: lifelong
  max_steps: 256
  num_agents: 128
  pibt_lead: true
  pibt_swap: true
  instances:
    - {weight: 3, size: [17, 21], density: [0.1, 0.3], agents: [32, 64]}
    - {weight: 1, map_file: configs/maps/warehouse-6-4-2x6-2-2.map, agents: [64, 128]}
    - {weight: 1, map_file: "movingai:room-32-32-4.map", agents: [16, 96]}
train:
  max_minutes: 60
  eval_every: 8192
  eval_episodes: 8
  checkpoint_every: 8192
