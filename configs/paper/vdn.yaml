# vdn on the paper's training case, with the Table I hyper-parameters of ../local.yaml.
base: ../local.yaml
name: vdn
env: {conflict_mode: bans}
train: {method: vdn}
