# Lifelong tasks (issue 22, docs/env.md "Lifelong tasks"): the crowd policy fine-tuned on task
# streams. Start it from the shipped crowd checkpoint:
#   poaql train --config configs/lifelong.yaml --init checkpoints/poaql-crowd --workers 1
# Every agent gets its next goal as soon as it finishes a task; episodes run to the 256-step
# horizon. Each agent's returns end with its task (docs/learning.md, "Lifelong tasks"), so the
# values keep their one-shot meaning. The maps are the lifelong cases' (the generated warehouse
# and den312d) and a 32 x 32 room, with 32 to 192 agents per episode (agent slots); the shield
# plays with both of its rules, as in evaluation.
base: crowd.yaml
name: lifelong
env:
  tasks: lifelong
  max_steps: 256
  num_agents: 192
  pibt_lead: true
  pibt_swap: true
  instances:
    - {weight: 2, map_file: configs/maps/warehouse-6-4-2x6-2-2.map, agents: [32, 192]}
    - {weight: 1, map_file: "movingai:den312d.map", agents: [32, 192]}
    - {weight: 1, map_file: "movingai:room-32-32-4.map", agents: [16, 128]}
train:
  max_minutes: 40
  eval_every: 10000
  eval_episodes: 8
  checkpoint_every: 10000
