"""What one `poaql experiment paper` invocation trains, evaluates and reports (`Plan`).

Its own module, below experiment.py, carry.py and the report's modules, so that each of them
can name it without importing the others. What the report tells beyond the paper (which
checkpoints the beyond-the-paper section compares with, which other sections it shows) is the
plan's `story` (story.py, configs/report/paper.yaml)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from poaql_dist.methods import METHOD_NAMES, POAQL
from poaql_dist.report.story import Story, paper_story

METHODS = METHOD_NAMES  # trained in this order (poaql_dist/methods.py)
REFERENCES = ("greedy", "pibt")
FULL_MINUTES = 120.0  # budget 1.0: the "within 2 hours of training"


@dataclass(frozen=True)
class Plan:
    """What one `poaql experiment paper` invocation trains and evaluates."""

    root: Path = Path("runs/paper")
    """Folder of the experiment: train/, eval/, logs/ (git-ignored working state)."""
    results: Path = Path("RESULTS.md")
    """The report written by the report stage."""
    artifacts: Path = Path("docs/results")
    """What the report links to, meant to be committed with it: the Fig. 4 PNGs and the
    inputs of its tables, episodes.parquet (every evaluated episode), training.parquet and
    unfinished.parquet (the training and why-undone rows), so that every table can be
    rebuilt from these files (tests/test_results_md.py) and carried over (carry.py)."""
    budget: float = 1.0
    """Training wall-clock per method, as a share of 120 minutes."""
    methods: tuple[str, ...] = METHODS
    """Methods to train (configs/paper/<method>.yaml)."""
    configs: Path = Path("configs/paper")
    """Folder of the training recipes."""
    workers: int = 0
    """Rollout workers per training (0 = serial; >0 runs Ray inside each training)."""
    parallel: int = 1
    """Trainings, and evaluation processes, run at once."""
    episodes: int = 100
    """Fixed instances per case."""
    episodes_100: int = 100
    """Fixed instances per 100 x 100 case (the costliest: up to 200 agents for 1000 steps),
    except Table III's 100 x 100 / 100-agent case, whose goal is measured on `episodes`."""
    episodes_maps: int = 100
    """Fixed instances per real-map case."""
    episodes_table3_100: int = 0
    """Fixed instances of Table III's 100 x 100 / 100-agent case; 0 means `episodes` (its goal
    is measured on the full count). Less for policies that only need a row there."""
    generalize: tuple[str, ...] = (POAQL.name, "greedy", "pibt")
    """Policies evaluated on all 27 cases (and the real maps); every policy gets the training
    case and the Table III cases."""
    extra: tuple[tuple[str, str], ...] = ()
    """Further (name, checkpoint) policies, e.g. a longer-trained committed checkpoint."""
    beyond: tuple[str, ...] = ()
    """Extra checkpoints that go beyond the paper (e.g. POAQL with the cost-to-go heuristic):
    evaluated as `generalize` policies and on the story's own maps (`story.beyond.maps`:
    den312d), and reported in a section of their own beside `story.beyond.compare`, not in the
    paper's tables."""
    maps_dir: Path | None = None
    """Folder of the MovingAI maps; None skips the real-map cases."""
    stages: tuple[str, ...] = ("train", "eval", "report")
    """Stages to run, of carry-over (carry.py; never by default), train, eval and report."""
    only: tuple[str, ...] = ()
    """Evaluate only these policies (all when empty), e.g. to split the eval stage over
    several processes or machines that share the experiment folder."""
    env: dict[str, str] = field(default_factory=dict)
    """Extra environment variables of the subprocesses."""
    story: Story = field(default_factory=paper_story)
    """What the report tells beyond the paper's tables (story.py): by default this
    repository's, configs/report/paper.yaml."""

    @property
    def minutes(self) -> float:
        return self.budget * FULL_MINUTES

    def run_dir(self, method: str) -> Path:
        return self.root / "train" / method
