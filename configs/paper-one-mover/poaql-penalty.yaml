# poaql-penalty under the one-mover vertex rule (docs/env.md: PRIMAL/DHC's reading): in a vertex
# conflict among movers only, one mover drawn by the env's generator goes, the others are
# stopped and penalised. Everything else as ../paper/poaql-penalty.yaml. Its default run folder is
# runs/poaql-penalty like the all_stop recipe's: resuming one with the other is refused (the rules differ).
base: ../paper/poaql-penalty.yaml
env: {penalty_rule: one_mover}
