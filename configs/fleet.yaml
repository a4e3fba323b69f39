# Warehouse fleets (issue 32, docs/fleet.md): the lifelong policy fine-tuned at fleet density
# under the benchmark's counting rule (env.goal_rule: stay, a task done on arrival). Start it
# from the shipped lifelong checkpoint:
#   poaql train --config configs/fleet.yaml --init checkpoints/poaql-lifelong --workers 1
# (checkpoints/poaql-fleet: this recipe with --serial on one core of the 2-core machine,
# 45 minutes; docs/fleet.md).
# The maps are 48 x 64 windows of LoRR 2023's warehouse_large and sortation_large
# (configs/maps/lorr/README.md says how they were cut), each holding from half to all of the
# agents per free cell that 10,000 robots give on the whole map (0.26 on warehouse_large,
# 0.18 on sortation_large). The evaluation plays the whole 500 x 140 maps.
base: lifelong.yaml
name: fleet
env:
  goal_rule: stay
  # The crisscross guidance the fleet plays under (docs/fleet.md "Guidance"): the policy's
  # cost-to-go inputs are the guided ones in training as in evaluation.
  guidance: crisscross
  guidance_weight: 2
  guidance_period: 3
  num_agents: 480
  instances:
    - {weight: 1, map_file: configs/maps/lorr/warehouse_large-win-0-0-48x64.map, agents: [232, 465]}
    - {weight: 1, map_file: configs/maps/lorr/warehouse_large-win-46-218-48x64.map, agents: [199, 398]}
    - {weight: 1, map_file: configs/maps/lorr/sortation_large-win-0-0-48x64.map, agents: [225, 450]}
    - {weight: 1, map_file: configs/maps/lorr/sortation_large-win-46-218-48x64.map, agents: [212, 424]}
train:
  max_minutes: 45
  eval_every: 8000
  eval_episodes: 4
  checkpoint_every: 4000
