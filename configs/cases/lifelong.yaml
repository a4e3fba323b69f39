# The lifelong cases of issue 22: `poaql eval --cases configs/cases/lifelong.yaml --tasks
# lifelong`. The generated warehouse (configs/maps/, 596 free cells) and den312d (2,445 free
# cells) at 64, 128 and 256 agents; horizons 256 and 512 steps.
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 64, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 128, max_steps: 256}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 256, max_steps: 256}
- {map_file: "movingai:den312d.map", agents: 64, max_steps: 512}
- {map_file: "movingai:den312d.map", agents: 128, max_steps: 512}
- {map_file: "movingai:den312d.map", agents: 256, max_steps: 512}
