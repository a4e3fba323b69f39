# poaql on the paper's training case, with the Table I hyper-parameters of ../local.yaml.
base: ../local.yaml
name: poaql
env: {conflict_mode: bans}
train: {method: poaql}
