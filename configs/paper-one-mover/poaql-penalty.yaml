# poaql-penalty under the one-mover vertex rule (docs/env.md: PRIMAL/DHC's reading): in a vertex
# conflict among movers only, one mover drawn by the env's generator goes, the others are
# stopped and penalised. Everything else as ../paper/poaql-penalty.yaml.
base: ../paper/poaql-penalty.yaml
name: poaql-penalty-1m
env: {penalty_rule: one_mover}
