# The crowd cases of issue 19: `poaql eval --cases configs/cases/crowds.yaml`. Real MovingAI
# maps at 96-400 agents and the generated warehouse (configs/maps/, `poaql warehouse`) at one
# agent per 4 free cells; horizons are the default 10 x width.
- {map_file: "movingai:maze-32-32-2.map", agents: 96}
- {map_file: "movingai:room-32-32-4.map", agents: 128}
- {map_file: "movingai:random-32-32-20.map", agents: 192}
- {map_file: "movingai:den312d.map", agents: 400}
- {map_file: ../maps/warehouse-6-4-2x6-2-2.map, agents: 149}
