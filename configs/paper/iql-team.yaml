# iql-team on the paper's training case, with the Table I hyper-parameters of ../local.yaml.
base: ../local.yaml
name: iql-team
env: {conflict_mode: bans}
train: {method: iql-team}
