"""This repository's report: `poaql experiment paper` (RESULTS.md) and the report side of the
crowd and lifelong experiments (docs/crowds.md, docs/lifelong.md and their RESULTS.md sections).

It reads both floors below it: the evaluation protocol (cases, runner, unfinished agents,
plots, the crowd jobs) and the runtime's checkpoints and metrics. What the report tells beyond
the paper's own tables (which checkpoints, which sections) is its story, read from
configs/report/paper.yaml (story.py), not written here."""
