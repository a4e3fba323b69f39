# The story RESULTS.md tells beyond the paper's own tables (`poaql experiment paper --story`,
# poaql_dist/report/story.py): every key is required, and an unknown key is an error.
# The paper's tables, cases and goals come from the paper itself (evaluation/cases.py).

# The section of the --beyond checkpoints (here poaql-ctg: POAQL with the cost-to-go
# heuristic), after the paper's tables.
beyond:
  title: "Beyond the paper: POAQL with the cost-to-go heuristic"
  # What the --beyond checkpoints are, after "NAME is": {doc} and {recipe} become links to
  # `doc` and `recipe`, relative to the report.
  about: >-
    POAQL with the cost-to-go heuristic (the BFS distance to the goal on the obstacle map in
    place of the paper's Manhattan distance, {doc}) trained on a mix of random grids and real
    maps ({recipe}) instead of the paper's training case alone
  recipe: configs/ctg.yaml
  doc: docs/learning.md#the-cost-to-go-heuristic-modelheuristic-cost_to_go-beyond-the-paper
  # Whom they are compared with in the section (the --extra checkpoint poaql-w2 and the
  # reference planners); those of them that are --generalize policies also play `maps`.
  compare: [poaql-w2, greedy, pibt]
  # Real maps (MovingAI file names) played at the real-map agent counts only by the --beyond
  # checkpoints and `compare` (too costly for the rest); the paper's real-map table leaves them
  # out, the section shows them.
  maps: [den312d.map]
  goals:
    # On the training case no worse than `train_reference` was measured (SoC 101, complete
    # 0.996, success 0.96): SoC at most, complete and success at least these.
    train_reference: poaql-w2
    train_soc: 101.0
    train_complete: 0.99
    train_success: 0.93
    # Complete rate at least `maps_complete` on these maps (file stems), at every agent count.
    maps: [maze-32-32-2, room-32-32-4]
    maps_complete: 0.95
    # Complete rate at least `dense_complete` on every case of the 27 with density `dense`.
    dense: 0.3
    dense_complete: 0.95
    # SoC at most `soc_over_pibt` x PIBT's on every case of the 27 with density <= `sparse`.
    sparse: 0.2
    soc_over_pibt: 1.15

# The sections other experiments write into RESULTS.md, in order, after the beyond section:
# `experiment` (crowds, lifelong, pogema or fleet), its report, and its rows' folder under
# --artifacts. A section whose folder holds no rows is left out.
sections:
  - {experiment: crowds, report: docs/crowds.md, rows: crowds}
  - {experiment: lifelong, report: docs/lifelong.md, rows: lifelong}
  - {experiment: pogema, report: docs/pogema-results.md, rows: pogema}
  - {experiment: fleet, report: docs/fleet.md, rows: fleet}
