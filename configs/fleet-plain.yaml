# poaql-fleet2 fine-tuned under the shield it plays best with at fleet scale: PIBT's rules
# without the lead and the swap (issue 32, docs/fleet.md "The shield's rules at fleet scale":
# poaql-fleet2 played without them does 41.25 / 43.48 at 10,000 robots against 41.15 / 43.25
# with them, and the swap jams PIBT's own ranking on warehouse_large). Start it from poaql-fleet2:
#   poaql train --config configs/fleet-plain.yaml --init checkpoints/poaql-fleet2 --serial
# The windows and the guidance are configs/fleet-tuned.yaml's. Tried December 25: 40 minutes of
# it scored 40.76 / 43.34 at 10,000 robots, below poaql-fleet2 played under the same rules
# (41.25 / 43.48), so no checkpoint of it ships (docs/fleet.md, "A fine-tune under the plain
# shield"); it stays as the recipe.
base: fleet-tuned.yaml
name: fleet-plain
env:
  pibt_lead: false
  pibt_swap: false
train:
  max_minutes: 40
