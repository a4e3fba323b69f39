"""The Ray runtime: one shared local Ray instance (num_cpus=2), a short end-to-end training,
a rollout worker killed with SIGKILL, a crashed replay shard and learner, malformed chunks."""

from __future__ import annotations

import os
import signal
import time

import pytest

ray = pytest.importorskip("ray")

from poaql_dist.chunks.wire import encode_chunk  # noqa: E402
from poaql_dist.config import load_config  # noqa: E402
from poaql_dist.runtime.driver import Counters, Trainer  # noqa: E402
from poaql_dist.storage import save_checkpoint  # noqa: E402
from tests import conftest  # noqa: E402

pytestmark = [pytest.mark.ray, pytest.mark.slow]

TINY = [
    *conftest.TINY,
    *conftest.SMALL_NETS,
    "train.chunk_steps=8",
    "train.replay_capacity=4000",
    "train.learning_starts=100",
    "train.eval_every=0",
    "train.log_every=200",
    "train.checkpoint_every=100000",
    "runtime.workers=2",
    "runtime.sync_every=5",
    "runtime.worker_cpus=0.5",
    "runtime.learner_cpus=0.5",
    "runtime.replay_cpus=0.25",
    "runtime.dashboard_port=0",
]


@pytest.fixture(scope="module")
def ray_session():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def get_when_up(method, timeout=60.0):
    """ray.get(method.remote()), retried while the actor restarts."""
    deadline = time.time() + timeout
    while True:
        try:
            return ray.get(method.remote(), timeout=30)
        except ray.exceptions.RayActorError:
            assert time.time() < deadline, "actor did not come back"
            time.sleep(0.5)


def steps_until(parts, predicate, timeout=90.0):
    """Call parts.step until predicate(progress totals) holds; returns the totals."""
    totals = {"env_steps": 0, "updates": 0, "inserted": 0}
    deadline = time.time() + timeout
    while time.time() < deadline:
        prog = parts.step(0.5)
        totals["env_steps"] += prog.env_steps
        totals["updates"] += prog.updates
        totals["inserted"] += prog.samples_inserted
        if predicate(totals):
            return totals
    raise AssertionError(f"timed out: {totals}")


def test_end_to_end_training_writes_the_run_directory(ray_session, tmp_path):
    from poaql_dist.runtime.distributed import RayParts

    cfg = load_config(None, [*TINY, "train.total_env_steps=800", "name=e2e"])
    trainer = Trainer(cfg, tmp_path / "e2e", parts_factory=RayParts)
    trainer.run()
    run = tmp_path / "e2e"
    assert (run / "config.yaml").is_file()
    assert list((run / "checkpoints").glob("ckpt-*.pt"))
    assert (run / "replay" / "ego.arrow").is_file()
    import pyarrow.parquet as pq

    from poaql_dist.metric_names import columns

    table = pq.read_table(run / "metrics.parquet")
    assert tuple(table.column_names) == columns(serial=False)  # the table's, in its order
    assert trainer.counters.env_steps >= 800
    assert trainer.counters.updates > 0
    import json

    learners = json.loads((run / "learners.json").read_text())
    assert [r["rank"] for r in learners["ranks"]] == [0] and learners["group_rebuilds"] == 0
    assert learners["ranks"][0]["updates"] > 0


def test_killed_worker_restarts_and_training_goes_on(ray_session, tmp_path):
    from poaql_dist.runtime.distributed import RayParts

    cfg = load_config(None, [*TINY, "name=faults"])
    parts = RayParts(cfg, Counters(), tmp_path / "faults")
    try:
        steps_until(parts, lambda t: t["updates"] > 5 and t["env_steps"] > 200)
        ego_before, _ = parts.replay_sizes()
        pid = ray.get(parts.workers[0].actor.pid.remote())
        os.kill(pid, signal.SIGKILL)
        # The supervisor sees the failed loop, Ray restarts the actor, the loop resumes.
        after = steps_until(parts, lambda t: t["env_steps"] > 300 and parts.restarts[0] >= 1)
        assert parts.restarts == {0: 1, 1: 0}
        new_pid = get_when_up(parts.workers[0].actor.pid)
        assert new_pid != pid
        ego_after, _ = parts.replay_sizes()
        assert ego_after >= ego_before  # nothing already in replay was lost
        status = parts.coordinator.status()
        assert [w["restarts"] for w in status["workers"]] == [1, 0]
        # The restarted worker adopted current weights (a version newer than the initial one).
        steps_until(
            parts,
            lambda t: parts.coordinator.status()["workers"][0].get("policy_version", -1) >= 0,
        )
        assert after["updates"] > 0

        # Malformed chunks are rejected, counted, and change nothing.
        shard = parts.shards[0]
        good = shard.stats().result()
        from poaql_dist.learning.rollout import Rollout

        payload = encode_chunk(Rollout(cfg).collect(2, 0.5))
        for bad in (
            b"garbage",
            payload[: len(payload) // 2],
            payload.replace(b"schema", b"schemX"),
        ):
            reply = ray.get(shard.actor.add_encoded.remote(bad))
            assert reply.accepted is False
        assert shard.stats().result().rejected == good.rejected + 3

        # A crashed replay shard restores from its latest snapshot.
        # (its size is read before the snapshot: the workers go on adding chunks, so a size
        # read after it can exceed what the snapshot holds; CI failed on that, 2,259 < 2,338)
        saved = shard.stats().result().ego
        parts.save_replay(tmp_path / "faults" / "replay")
        os.kill(get_when_up(shard.actor.pid), signal.SIGKILL)
        restored = get_when_up(shard.actor.stats)
        assert restored.restored is True and restored.ego >= saved

        # A crashed learner: the group (of one) is rebuilt from the latest checkpoint and the
        # run continues.
        save_checkpoint(
            tmp_path / "faults" / "checkpoints",
            123,
            {"config": cfg.to_dict(), "learner": parts.learner_state(), "counters": {}},
        )
        os.kill(get_when_up(parts.learner.actor.pid), signal.SIGKILL)
        steps_until(parts, lambda t: parts.learner_restarts >= 1 and t["updates"] > 3, timeout=120)
        assert get_when_up(parts.learner.actor.restored).endswith("ckpt-000000000123.pt")
        assert parts.learner_restarts == 1 and parts.supervisor.rank_restarts == [1]
    finally:
        parts.close()


def test_a_learner_group_of_two_trains_in_lockstep_and_survives_a_killed_rank(
    ray_session, tmp_path
):
    """runtime.learners=2: both ranks in one gloo group draw their own batches (the replay
    ratio counts both), stay bit-identical, and a SIGKILLed rank makes the driver rebuild the
    group from the latest checkpoint: one kill, one restart, no hang on a collective."""
    import numpy as np

    from poaql_dist.runtime.distributed import RayParts

    cfg = load_config(
        None, [*TINY, "runtime.workers=1", "runtime.learners=2", "runtime.learner_timeout_s=30"]
    )
    run = tmp_path / "group"
    parts = RayParts(cfg, Counters(), run)
    try:
        totals = steps_until(parts, lambda t: t["updates"] >= 10)
        drawn = parts.shards[0].stats().result().drawn
        assert drawn >= 2 * 10 * cfg.train.batch_size  # two batches per group update
        # Ranks may be one update apart when read (each is read between its own updates):
        # read until their update counts agree; then the parameters must be identical.
        for _ in range(50):
            a, b = ray.get([r.actor.parameters.remote() for r in parts.learners])
            if a["updates"] == b["updates"]:
                break
        assert a["updates"] == b["updates"] >= 10
        assert all(np.array_equal(a[k], b[k]) for k in a)
        status = parts.coordinator.status()
        ranks = status["learner"]["ranks"]
        assert [r["rank"] for r in ranks] == [0, 1] and all(r["alive"] for r in ranks)
        assert all(r["updates_per_s"] >= 0 and r["restarts"] == 0 for r in ranks)

        save_checkpoint(
            run / "checkpoints",
            777,
            {"config": cfg.to_dict(), "learner": parts.learner_state(), "counters": {}},
        )
        before = totals["updates"]
        os.kill(ray.get(parts.learners[1].actor.pid.remote()), signal.SIGKILL)
        after = steps_until(parts, lambda t: parts.learner_restarts >= 1 and t["updates"] > 5)
        assert after["updates"] > 5 and before >= 10
        assert parts.learner_restarts == 1 and parts.supervisor.rank_restarts == [0, 1]
        assert ray.get(parts.learners[0].actor.restored.remote()).endswith("ckpt-000000000777.pt")
        status = parts.coordinator.status()
        assert status["learner"]["group_rebuilds"] == 1
        assert [r["restarts"] for r in status["learner"]["ranks"]] == [0, 1]
    finally:
        parts.close()


def test_status_page_in_a_real_browser_during_a_run(ray_session, tmp_path):
    import re
    import threading

    from poaql_dist.runtime.distributed import RayParts
    from tests.browser import dump_dom, find_chromium
    from tests.conftest import require

    require(
        find_chromium() is not None,
        "headless Chromium is not installed (Debian: apt-get install -y chromium)",
    )
    cfg = load_config(
        None, [*TINY, "train.total_env_steps=100000", "train.log_every=100", "name=ui"]
    )
    trainer = Trainer(cfg, tmp_path / "ui", parts_factory=RayParts)
    thread = threading.Thread(target=trainer.run, daemon=True)
    thread.start()
    try:

        def figures():
            dom = dump_dom(trainer.parts.url, budget_ms=2500)
            steps = re.search(r'id="env-steps">([^<]*)<', dom)
            assert steps is not None, dom[:500]
            return int(steps.group(1) or 0), dom

        deadline = time.time() + 90
        first, _ = figures()
        while first == 0 and time.time() < deadline:
            time.sleep(2)
            first, _ = figures()
        time.sleep(6)
        second, dom = figures()
        assert second > first > 0  # the rendered figures change while the run goes on
        assert 'id="v-env_steps_per_s"' in dom and "<polyline" in dom
        assert re.search(r"<th>worker</th>", dom)  # the workers table rendered
    finally:
        trainer._stop = True
        thread.join(timeout=120)
    assert not thread.is_alive()
