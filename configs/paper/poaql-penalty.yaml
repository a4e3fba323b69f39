# poaql-penalty on the paper's training case, with the Table I hyper-parameters of ../local.yaml.
base: ../local.yaml
name: poaql-penalty
env: {conflict_mode: penalty, penalty_rule: all_stop}
train: {method: poaql-penalty}
