"""`env.map_file` and `env.instances`: training on map files and weighted mixes of sources
(poaql_dist/env/sources.py), on hand-drawn MovingAI maps written to tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from poaql_dist.cli import main
from poaql_dist.config import ConfigError, config_from_dict, load_config, save_config
from poaql_dist.env.batched import WarehouseEnv
from poaql_dist.env.config import EnvConfig
from poaql_dist.env.distances import component_labels
from poaql_dist.env.instance import InstanceError
from poaql_dist.env.instances import check_instance
from poaql_dist.env.rules import CELL_OBSTACLE
from poaql_dist.env.sources import map_digests, resolve_env, source_for
from poaql_dist.storage import load_latest

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

# 4 x 6: a 2x2 pocket at the top-left (4 cells) and a 4x3 room on the right (12 cells, the
# largest component). Column 2 and the bottom-left are walls.
TWO_ROOMS = [
    "..@...",
    "..@...",
    "@@T...",
    "@@@...",
]
# 6 x 6 for the CLI training (configs/debug.yaml is 6x6 with 3 agents).
SIX = [
    "......",
    ".@@...",
    "......",
    "...@..",
    "......",
    "..@...",
]
# Two components of 2 cells: 3 agents never fit.
CRAMPED = ["..@.."]


def write_map(path: Path, rows: list[str]) -> Path:
    """A MovingAI .map file of the drawn rows ('.' free, '@'/'T' blocked)."""
    path.write_text(
        f"type octile\nheight {len(rows)}\nwidth {len(rows[0])}\nmap\n" + "\n".join(rows)
    )
    return path


def drawn(rows: list[str]) -> np.ndarray:
    return np.array([[ch != "." for ch in row] for row in rows], dtype=bool)


def env_of(*overrides: str, agents: int = 3) -> EnvConfig:
    return load_config(None, [f"env.num_agents={agents}", *overrides]).env


def mix(*entries: str) -> str:
    return "env.instances=[" + ", ".join(entries) + "]"


@pytest.fixture
def rooms(tmp_path: Path) -> Path:
    return write_map(tmp_path / "two-rooms.map", TWO_ROOMS)


# --------------------------------------------------------------------------------------------
# Canvas, padding, placement


def test_a_map_file_sets_the_grid_to_the_map(rooms: Path, monkeypatch) -> None:
    monkeypatch.chdir(rooms.parent)
    env = env_of("env.map_file=two-rooms.map")
    assert (env.height, env.width) == (4, 6)
    assert env.map_file == str(rooms)  # outside the repository: absolute (docs/env.md)
    assert env.horizon == 60  # 10 x the canvas width
    inst = source_for(env)(0, np.random.default_rng(0))
    assert inst.name == "map-two-rooms-n3"
    assert np.array_equal(inst.obstacles, drawn(TWO_ROOMS))


def test_starts_and_goals_lie_in_the_largest_free_component(rooms: Path) -> None:
    env = env_of(f"env.map_file={rooms}", agents=6)
    labels = component_labels(drawn(TWO_ROOMS))
    room = labels[0, 3]
    assert room != labels[0, 0]
    draw = source_for(env)
    for seed in range(40):
        inst = draw(0, np.random.default_rng(seed))
        check_instance(inst)  # distinct, free, reachable, goal != own start
        cells = np.concatenate([inst.starts, inst.goals])
        assert all(labels[r, c] == room for r, c in cells.tolist()), seed


def test_a_mix_has_the_canvas_of_its_largest_source_padded_with_obstacles(rooms: Path) -> None:
    # The map is 4x6, the random grids 3x3 to 5x5: the canvas is 5 rows x 6 columns.
    env = env_of(mix(f"{{map_file: {rooms}}}", "{size: [3, 5], density: 0}"))
    assert (env.height, env.width) == (5, 6)
    draw = source_for(env)
    seen = set()
    for seed in range(60):
        inst = draw(0, np.random.default_rng(seed))
        assert inst.obstacles.shape == (5, 6)
        check_instance(inst)
        if inst.name.startswith("map-"):
            seen.add("map")
            assert inst.name == "map-two-rooms-n3"
            assert np.array_equal(inst.obstacles[:4], drawn(TWO_ROOMS))
            assert inst.obstacles[4].all()  # the padding row
        else:
            side = int(inst.name.split("-")[1].split("x")[0])
            seen.add(side)
            assert inst.name == f"random-{side}x{side}-d0-n3"
            assert not inst.obstacles[:side, :side].any()  # density 0: all free
            assert inst.obstacles[side:].all() and inst.obstacles[:, side:].all()
            assert (inst.starts < side).all() and (inst.goals < side).all()
    assert seen == {"map", 3, 4, 5}


def test_padding_looks_like_a_wall_in_the_views(tmp_path: Path) -> None:
    """A 3x3 grid on a 5x5 canvas: the padding cells show as obstacles, like the world
    beyond the canvas edge."""
    small = write_map(tmp_path / "small.map", ["...", "...", "..."])
    env_cfg = env_of(mix(f"{{map_file: {small}}}", "{size: 5, density: 0, weight: 1e-9}"), agents=2)
    assert (env_cfg.height, env_cfg.width) == (5, 5)
    env = WarehouseEnv(env_cfg, batch=3)
    obs = env.reset(seed=1)
    r = env_cfg.radius
    for b in range(3):
        assert env.instances[b].name == "map-small-n2"
        for i, (pr, pc) in enumerate(env.pos[b].tolist()):
            for dr in range(env_cfg.fov):
                for dc in range(env_cfg.fov):
                    rr, cc = pr + dr - r, pc + dc - r
                    if not (0 <= rr < 3 and 0 <= cc < 3):
                        assert obs.view[b, i, dr, dc] == CELL_OBSTACLE


def test_random_density_is_drawn_from_its_range(tmp_path: Path) -> None:
    env = env_of(mix("{size: 8, density: [0.1, 0.3]}"))
    densities = {
        float(source_for(env)(0, np.random.default_rng(s)).name.split("-d")[1].split("-")[0])
        for s in range(30)
    }
    assert len(densities) > 5 and all(0.1 <= d <= 0.3 for d in densities)
    # density left out: env.density.
    env = env_of(mix("{size: 8}"), "env.density=0.15")
    assert source_for(env)(0, np.random.default_rng(0)).name == "random-8x8-d0.15-n3"


# --------------------------------------------------------------------------------------------
# Determinism and weights


def test_a_seed_names_an_episode(rooms: Path) -> None:
    env = env_of(mix(f"{{weight: 2, map_file: {rooms}}}", "{size: [3, 5], density: [0, 0.3]}"))

    def episodes(seed: int) -> list[tuple]:
        """The first instances of a batch of 2 reset with `seed`, then 5 more drawn from
        env 0's generator (what its next episodes play)."""
        e = WarehouseEnv(env, batch=2)
        e.reset(seed=seed)
        more = [e.source(0, e.generators[0]) for _ in range(5)]
        return [
            (i.name, i.obstacles.tobytes(), i.starts.tolist(), i.goals.tolist())
            for i in [*e.instances, *more]
        ]

    assert episodes(7) == episodes(7)
    assert episodes(7) != episodes(8)


def test_a_negligible_weight_is_never_drawn(rooms: Path) -> None:
    for first_heavy in (True, False):
        w_map, w_rand = (1, 1e-9) if first_heavy else (1e-9, 1)
        env = env_of(
            mix(f"{{weight: {w_map}, map_file: {rooms}}}", f"{{weight: {w_rand}, size: 3}}")
        )
        draw = source_for(env)
        names = {draw(0, np.random.default_rng(s)).name[:4] for s in range(50)}
        assert names == ({"map-"} if first_heavy else {"rand"})


def test_the_source_is_the_first_weighted_choice_of_the_generator(rooms: Path) -> None:
    """Each env draws its episode's source with Generator.choice(len, p=weights / sum) before
    anything else: computed independently here from fresh generators of the same seeds."""
    env = env_of(mix(f"{{weight: 3, map_file: {rooms}}}", "{weight: 1, size: 3}"))
    draw = source_for(env)
    p = np.array([3.0, 1.0]) / 4.0
    picks = []
    for seed in range(200):
        expected = int(np.random.default_rng(seed).choice(2, p=p))
        got = draw(0, np.random.default_rng(seed)).name
        assert got.startswith("map-" if expected == 0 else "random-"), seed
        picks.append(expected)
    assert 130 <= picks.count(0) <= 170  # Binomial(200, 0.75): mean 150, sd 6.1


# --------------------------------------------------------------------------------------------
# Config: --set parsing, round trips


def test_instances_parse_from_yaml_and_set_and_round_trip(rooms: Path, tmp_path: Path) -> None:
    text = mix(
        "{weight: 2, size: [3, 5], density: [0.1, 0.3]}", f"{{weight: 1e-9, map_file: {rooms}}}"
    )
    cfg = load_config(None, ["env.num_agents=3", text])
    hash(cfg)  # stays hashable (limits are cached per config)
    spec = cfg.env.instances
    assert spec is not None and [s.weight for s in spec] == [2.0, 1e-9]  # YAML's '1e-9' string
    assert spec[0].size == (3, 5) and spec[0].density == (0.1, 0.3)
    assert spec[1].map_file == str(rooms)
    # A YAML file, the saved run config, and a checkpoint-style dict all load back equal.
    conf = tmp_path / "mix.yaml"
    conf.write_text(
        yaml.safe_dump(
            {
                "env": {
                    "num_agents": 3,
                    "instances": [
                        {"weight": 2, "size": [3, 5], "density": [0.1, 0.3]},
                        {"weight": "1e-9", "map_file": str(rooms)},
                    ],
                }
            }
        )
    )
    assert load_config(conf).env == cfg.env
    save_config(cfg, tmp_path / "saved.yaml")
    assert load_config(tmp_path / "saved.yaml") == cfg
    assert config_from_dict(yaml.safe_load(yaml.safe_dump(cfg.to_dict()))) == cfg
    assert resolve_env(cfg.env) == cfg.env  # idempotent


def test_movingai_names_resolve_in_the_benchmark_folder(tmp_path: Path, monkeypatch) -> None:
    write_map(tmp_path / "bench.map", TWO_ROOMS)
    monkeypatch.setenv("POAQL_MOVINGAI_DIR", str(tmp_path))
    env = env_of("env.map_file=movingai:bench.map")
    assert env.map_file == "movingai:bench.map"  # kept symbolic: resolved on each machine
    assert (env.height, env.width) == (4, 6)
    env = env_of(mix("{map_file: movingai:bench.map}"))
    assert (env.height, env.width) == (4, 6)
    monkeypatch.setattr("poaql_dist.env.sources.benchmark_maps_dir", lambda: tmp_path / "absent")
    with pytest.raises(
        ConfigError, match=r"movingai:bench.map: the MovingAI maps folder .*absent does not exist"
    ):
        env_of("env.map_file=movingai:bench.map")


def test_height_and_width_left_at_defaults_give_way_to_the_canvas(rooms: Path) -> None:
    assert (env_of(f"env.map_file={rooms}", "env.height=4", "env.width=6").height) == 4
    local = load_config(CONFIGS / "local.yaml", [f"env.map_file={rooms}"])  # sets 10 x 10
    assert (local.env.height, local.env.width) == (4, 6)


def test_an_unresolved_env_config_is_refused(rooms: Path) -> None:
    with pytest.raises(
        InstanceError, match=r"the env is 10x10 but env.map_file needs a 4x6 canvas"
    ):
        WarehouseEnv(EnvConfig(map_file=str(rooms), num_agents=3))
    env = WarehouseEnv(resolve_env(EnvConfig(map_file=str(rooms), num_agents=3)))
    env.reset(seed=0)
    assert env.instances[0].name == "map-two-rooms-n3"


# --------------------------------------------------------------------------------------------
# One-line errors


def config_error(*overrides: str, agents: int = 3) -> str:
    with pytest.raises(ConfigError) as info:
        env_of(*overrides, agents=agents)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_missing_and_malformed_maps(tmp_path: Path) -> None:
    missing = tmp_path / "nope.map"
    assert config_error(f"env.map_file={missing}") == f"env.map_file: map file not found: {missing}"
    msg = config_error(mix("{size: 4}", f"{{map_file: {missing}}}"))
    assert msg == f"env.instances[1].map_file: map file not found: {missing}"
    bad = tmp_path / "bad.map"
    bad.write_text("type octile\nheight 2\nwidth x\nmap\n..\n..\n")
    msg = config_error(f"env.map_file={bad}")
    assert msg == "env.map_file: bad.map:3: expected 'width <positive integer>', got 'width x'"
    write_map(bad, ["..", ".?"])
    assert config_error(f"env.map_file={bad}").startswith(
        "env.map_file: bad.map:6: unknown character '?'"
    )


def test_a_map_too_small_for_the_agents(tmp_path: Path) -> None:
    cramped = write_map(tmp_path / "cramped.map", CRAMPED)
    expected = "cramped.map: its largest connected component has 2 free cells, fewer than the 3 that 3 agents need"
    assert config_error(f"env.map_file={cramped}") == f"env.map_file: {expected}"
    assert config_error(mix(f"{{map_file: {cramped}}}")) == f"env.instances[0].map_file: {expected}"


def test_map_file_and_instances_are_exclusive(rooms: Path) -> None:
    msg = config_error(f"env.map_file={rooms}", mix("{size: 4}"))
    assert msg.startswith("env.map_file and env.instances are both set: give one")
    msg = config_error(mix(f"{{map_file: {rooms}, size: 4}}"))
    assert (
        msg
        == "env.instances[0]: map_file cannot be combined with size or density (one source each)"
    )
    msg = config_error(mix("{weight: 2}"))
    assert msg == "env.instances[0]: give map_file (a .map file) or size (a random grid)"


@pytest.mark.parametrize("weight", ["0", "-1", "heavy", "true", ".nan", "[1]"])
def test_bad_weights(weight: str) -> None:
    msg = config_error(mix("{size: 4}", f"{{size: 4, weight: {weight}}}"))
    assert msg.startswith("env.instances[1].weight must be a number > 0, got ")


@pytest.mark.parametrize("value", ["[]", "foo", "{size: 4}"])
def test_instances_must_be_a_non_empty_list(value: str) -> None:
    msg = config_error(f"env.instances={value}")
    assert msg.startswith("env.instances must be a non-empty list of sources, got ")


def test_entries_must_be_mappings_with_known_keys() -> None:
    msg = config_error(mix("{sizes: 4}"))
    assert msg == (
        "env.instances[0]: unknown key 'sizes' (valid: weight, map_file, size, density, "
        "agents, problem)"
    )
    assert config_error(mix("a.map")).startswith("env.instances[0]: expected a mapping like")


@pytest.mark.parametrize("size", ["[5, 3]", "0", "2.5", "[1, 2, 3]", "'big'", "true"])
def test_bad_size_ranges(size: str) -> None:
    msg = config_error(mix(f"{{size: {size}}}"))
    assert msg.startswith("env.instances[0].size must be a side >= 1 or a range [low, high]")


@pytest.mark.parametrize("density", ["[0.3, 0.1]", "1.0", "-0.1", "x", "[0.1]", "[0.1, 1]"])
def test_bad_density_ranges(density: str) -> None:
    msg = config_error(mix(f"{{size: 4, density: {density}}}"))
    assert msg.startswith("env.instances[0].density must be a number or a range [low, high]")


def test_a_random_source_too_small_for_the_agents() -> None:
    msg = config_error(mix("{size: [2, 9]}"), agents=5)
    assert (
        msg
        == "env.instances[0]: a 2x2 grid (the smallest of size [2, 9]) has 4 cells, fewer than the 5 that 5 agents need"
    )


def test_height_or_width_set_against_the_canvas(rooms: Path) -> None:
    msg = config_error(f"env.map_file={rooms}", "env.height=7")
    assert msg == (
        "env.height=7 disagrees with the 4x6 canvas of env.map_file (its largest source): "
        "leave env.height and env.width unset or set them to 4 and 6"
    )
    assert config_error(mix("{size: 5}"), "env.width=3").startswith(
        "env.width=3 disagrees with the 5x5 canvas of env.instances"
    )


# --------------------------------------------------------------------------------------------
# Through the command line


def test_poaql_train_on_a_map_file(tmp_path: Path, capsys) -> None:
    six = write_map(tmp_path / "six.map", SIX)
    argv = [
        "train", "--config", str(CONFIGS / "debug.yaml"), "--serial", "--runs", str(tmp_path / "runs"),
        "--set", f"env.map_file={six}",
        "--set", "train.total_env_steps=160", "--set", "train.learning_starts=64",
        "--set", "train.eval_every=0", "--set", "train.checkpoint_every=128",
        "--set", "train.log_every=64", "--set", "train.num_envs=2",
    ]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    run_dir = tmp_path / "runs" / "debug"
    saved = load_config(run_dir / "config.yaml")
    assert saved.env.map_file == str(six) and (saved.env.height, saved.env.width) == (6, 6)
    assert config_from_dict(load_latest(run_dir)["config"]).env == saved.env


@pytest.fixture
def repository(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A stand-in repository (env.sources.REPOSITORY) with maps/rooms.map and maps/six.map,
    and a MovingAI folder with bench.map."""
    repo = tmp_path / "repo"
    (repo / "maps").mkdir(parents=True)
    write_map(repo / "maps" / "rooms.map", TWO_ROOMS)
    write_map(repo / "maps" / "six.map", SIX)
    (tmp_path / "bench").mkdir()
    write_map(tmp_path / "bench" / "bench.map", TWO_ROOMS)
    monkeypatch.setattr("poaql_dist.env.sources.REPOSITORY", repo)
    monkeypatch.setenv("POAQL_MOVINGAI_DIR", str(tmp_path / "bench"))
    return repo


def test_a_saved_config_names_its_maps_portably_and_loads_from_another_directory(
    repository: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Saved as the user wrote them from the repository's root: a repository file relative to
    the root (written here from its maps/ folder), a `movingai:` name as it is; a file outside
    the repository absolute. From another directory the saved config loads back equal, draws
    the same maps, and has the same map digests (what --resume compares)."""
    outside = write_map(tmp_path / "outside.map", TWO_ROOMS)
    monkeypatch.chdir(repository / "maps")
    entries = (
        "{map_file: rooms.map}",
        "{map_file: ../../outside.map}",
        "{map_file: movingai:bench.map}",
    )
    cfg = load_config(None, ["env.num_agents=3", mix(*entries)])
    names = ["maps/rooms.map", str(outside), "movingai:bench.map"]
    assert [s.map_file for s in cfg.env.instances or ()] == names
    save_config(cfg, tmp_path / "config.yaml")
    saved = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert [s["map_file"] for s in saved["env"]["instances"]] == names
    digests = map_digests(cfg.env)
    assert list(digests) == names and all(digests.values())
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    again = load_config(tmp_path / "config.yaml")
    assert again == cfg and resolve_env(again.env) == again.env
    assert map_digests(again.env) == digests
    draw = source_for(again.env)
    rng = np.random.default_rng(0)
    seen = {draw(0, rng).name for _ in range(60)}
    assert seen == {"map-rooms-n3", "map-outside-n3", "map-bench-n3"}


def test_a_relative_path_is_read_from_the_current_directory_first(
    repository: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """maps/six.map names the current directory's file where there is one (the user's own),
    the repository's where there is none."""
    (tmp_path / "mine" / "maps").mkdir(parents=True)
    mine = write_map(tmp_path / "mine" / "maps" / "six.map", TWO_ROOMS)
    monkeypatch.chdir(tmp_path / "mine")
    env = env_of("env.map_file=maps/six.map")
    assert env.map_file == str(mine) and (env.height, env.width) == (4, 6)
    monkeypatch.chdir(tmp_path)
    env = env_of("env.map_file=maps/six.map")
    assert env.map_file == "maps/six.map" and (env.height, env.width) == (6, 6)
    with pytest.raises(ConfigError, match=r"env.map_file: map file not found: maps/none.map$"):
        env_of("env.map_file=maps/none.map")


def test_poaql_train_resumes_a_map_run_from_another_directory(
    repository: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """Trained in the repository on maps/six.map, resumed from elsewhere by the run's folder:
    the saved config still says maps/six.map, and the run goes on to its new step count."""
    runs = tmp_path / "runs"
    monkeypatch.chdir(repository)
    argv = [
        "train", "--config", str(CONFIGS / "debug.yaml"), "--serial", "--runs", str(runs),
        "--set", "env.map_file=maps/six.map",
        "--set", "train.total_env_steps=96", "--set", "train.learning_starts=64",
        "--set", "train.eval_every=0", "--set", "train.checkpoint_every=96",
        "--set", "train.log_every=32", "--set", "train.num_envs=2",
    ]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    run_dir = runs / "debug"
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert saved["env"]["map_file"] == "maps/six.map"
    assert load_latest(run_dir)["config"]["env"]["map_file"] == "maps/six.map"
    monkeypatch.chdir(tmp_path)
    resume = ["train", "--resume", str(run_dir), "--serial", "--set", "train.total_env_steps=160"]
    assert main(resume) == 0, capsys.readouterr().err
    state = load_latest(run_dir)
    assert state["counters"]["env_steps"] >= 160
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["env"]["map_file"] == (
        "maps/six.map"
    )


def test_poaql_train_exits_2_on_an_impossible_map(tmp_path: Path, capsys) -> None:
    cramped = write_map(tmp_path / "cramped.map", CRAMPED)
    runs = tmp_path / "runs"
    argv = ["train", "--config", str(CONFIGS / "debug.yaml"), "--runs", str(runs)]
    code = main([*argv, "--set", f"env.map_file={cramped}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0] == (
        "poaql train: error: env.map_file: cramped.map: its largest connected component has "
        "2 free cells, fewer than the 3 that 3 agents need"
    )
    assert not runs.exists()


def test_the_periodic_evaluation_of_a_map_run_plays_its_own_sources(rooms: Path) -> None:
    """train.eval_every evaluates on fixed draws of the run's sources, not on random grids."""
    from poaql_dist.runtime.driver import _eval_instances

    cfg = load_config(None, ["env.num_agents=3", f"env.map_file={rooms}", "train.eval_episodes=4"])
    instances = _eval_instances(cfg)
    assert len(instances) == 4
    for inst in instances:
        assert np.array_equal(inst.obstacles, drawn(TWO_ROOMS))
        check_instance(inst)
    again = _eval_instances(cfg)
    assert [i.starts.tolist() for i in again] == [i.starts.tolist() for i in instances]


def test_a_random_source_whose_densest_corner_cannot_hold_the_agents() -> None:
    """Checked at load time (one trial of the smallest, densest grid), not hours into a run."""
    msg = config_error(mix("{size: [4, 20], density: [0.1, 0.6]}"), agents=16)
    assert "env.instances[0]" in msg and "4x4, density 0.6" in msg and "16 agents" in msg
    env_of(mix("{size: [6, 20], density: [0.1, 0.2]}"), agents=16)  # this one fits
