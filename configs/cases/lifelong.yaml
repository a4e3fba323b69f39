# The lifelong cases of issue 22: `poaql eval --cases configs/cases/lifelong.yaml --tasks
# lifelong`, or `poaql experiment lifelong`. The generated warehouse (configs/maps/, 596 free
# cells; horizon 256) at 32-384 agents and den312d (2,445 free cells; horizon 512) at 64-512
# agents: the issue's 64 / 128 / 256, and enough counts around them to see where throughput
# stops growing.
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 32, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 64, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 128, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 192, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 256, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 320, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 384, max_steps: 256}
- {map_file: "movingai:den312d.map", agents: 64, max_steps: 512}
- {map_file: "movingai:den312d.map", agents: 128, max_steps: 512}
- {map_file: "movingai:den312d.map", agents: 256, max_steps: 512}
- {map_file: "movingai:den312d.map", agents: 384, max_steps: 512}
- {map_file: "movingai:den312d.map", agents: 512, max_steps: 512}
