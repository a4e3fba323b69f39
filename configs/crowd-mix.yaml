# Crowds with a per-episode agent count (issue 19, docs/env.md "Agent slots"): the crowd recipe
# (configs/crowd.yaml) with each source drawing its agent count per episode, 8 to 160 agents,
# on random grids of side 20-48 and the MovingAI 32 x 32 maps, up to ~25 % of the free cells.
#   poaql train --config configs/crowd-mix.yaml --init checkpoints/poaql-crowd --workers 2
# env.num_agents is the number of agent slots (the largest count). Every step costs the
# networks over all 160 slots, so the sources keep similar counts together. Not trained for a
# shipped checkpoint yet: checkpoints/poaql-crowd was trained with configs/crowd.yaml.
base: crowd.yaml
name: crowd-mix
env:
  num_agents: 160
  instances:
    - {weight: 2, size: [20, 32], density: [0.1, 0.3], agents: [8, 64]}
    - {weight: 1, size: [40, 48], density: [0.1, 0.2], agents: [64, 160]}
    - {weight: 1, map_file: "movingai:maze-32-32-2.map", agents: [16, 96]}
    - {weight: 1, map_file: "movingai:room-32-32-4.map", agents: [16, 128]}
    - {weight: 1, map_file: "movingai:random-32-32-20.map", agents: [32, 160]}
