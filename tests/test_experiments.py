"""Experiments and the fixed-reward evaluation through the product's entry points: REST
(TestClient on the real app), the CLI (`backend.cli.main`), a real in-process Worker
executing the queued runs, and the shipped experiment files (validated by a dry run).

Tiny configs throughout (BC 1-2 epochs, horizon 30, a few trajectories): these check the
plumbing and the report's arithmetic, not learning quality (benchmarks/experiments.py)."""

from __future__ import annotations

import json
import math
import re
import statistics
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.config import Settings, experiments_dir
from backend.learn.fixed_reward import FrozenReward
from backend.store import Store
from backend.store.demos import DemoMeta
from backend.store.transfer import import_demos
from tests.conftest import DOOR_DEMOS, require_shared

SHORT = {"horizon": 30}
BC = {"eval_episodes": 1, "batch_size": 64}
AIRL = {"iterations": 2, "trajectories": 3, "eval_episodes": 1, "checkpoint_every": 1,
        "bc_epochs": 1, "disc_steps": 2, "disc_batch_size": 8, "disc_warmup_steps": 0,
        "vf_epochs": 1, "cg_iters": 3}
NPG = {"trajectories": 3, "eval_episodes": 1, "vf_epochs": 1, "cg_iters": 3,
       "checkpoint_every": 1}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A database with the first 5 door human demos, the app on it (auth off: a local
    admin), and a function that runs every runnable queued run with a real Worker."""
    from workers.worker import Worker

    db = tmp_path_factory.mktemp("experiments") / "exp.sqlite"
    settings = Settings(db=db, auth=False, workers=0, sampler_threads=1)
    store = Store.open(db)
    ids = import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door",
                       demonstrator="dapg-human")
    for demo_id in ids[5:]:
        store.demos.delete(demo_id)

    def work() -> list[str]:
        worker = Worker(settings)
        outcomes = []
        while (outcome := worker.run_once()) is not None:
            outcomes.append(outcome)
        worker.store.close()
        return outcomes

    with TestClient(create_app(settings)) as client:
        yield {"client": client, "store": store, "work": work, "db": db}
    store.close()


def bc_experiment(**extra) -> dict:
    body = {"name": "bc lr sweep", "tasks": ["door"], "seeds": [0, 1], "iterations": 2,
            "config": BC, "task_overrides": SHORT,
            "variants": [{"name": "lr 1e-3", "preset": "BC"},
                         {"name": "lr 1e-2", "preset": "BC", "config": {"lr": 0.01}}]}
    body.update(extra)
    return body


def test_bad_experiments_name_the_field_and_store_nothing(env):
    client = env["client"]
    base = bc_experiment()
    variants = base["variants"]
    cases = [
        ({"variants": [variants[0], {**variants[1], "name": "lr 1e-3"}]}, ["body", "variants", 1, "name"]),
        ({"variants": [variants[0], {**variants[1], "config": {"lrate": 1}}]},
         ["body", "variants", 1, "config", "lrate"]),
        ({"variants": [variants[0], {**variants[1], "config": {"lr": -1}}]},
         ["body", "variants", 1, "config", "lr"]),
        ({"config": {**BC, "eval_episodes": -1}}, ["body", "config", "eval_episodes"]),
        ({"iterations": 0}, ["body", "iterations"]),
        ({"variants": [{"name": "x", "preset": "AIRL + nothing"}]}, ["body", "variants", 0, "preset"]),
        ({"tasks": ["juggle"]}, ["body", "tasks", 0]),
        ({"demos": "tag:nothing"}, ["body", "demos"]),
        ({"demos": {"relocate": "all"}}, ["body", "demos", "door"]),
        ({"task_config": {"pen": {"bc_epochs": 1}}}, ["body", "task_config", "pen"]),
        ({"variants": [*variants, {"name": "fixed", "fixed_reward_of": "nobody"}]},
         ["body", "variants", 2, "fixed_reward_of"]),
        ({"variants": [*variants, {"name": "fixed", "fixed_reward_of": "lr 1e-3"}]},
         ["body", "variants", 2, "fixed_reward_of"]),
        ({"variants": [*variants, {"name": "x", "preset": "DAPG", "reward_iteration": 3}]},
         ["body", "variants", 2, "reward_iteration"]),
        ({"variants": [variants[0], {**variants[1], "seeds": [4, 4]}]},
         ["body", "variants", 1, "seeds"]),
        ({"seeds": [1, 1]}, ["body", "seeds"]),
        ({"name": "   "}, ["body", "name"]),
        ({"variants": [{**variants[0], "name": " "}]}, ["body", "variants", 0, "name"]),
        ({"variants": [{"name": "x", "algo": "AIRL"}]}, ["body", "variants", 0, "algo"]),
        ({"variants": [{**variants[0], "thesis": {"pen": 1.0}}]},
         ["body", "variants", 0, "thesis", "pen"]),
        # The typo is named where it is written, not as "a variant that learns no reward" at
        # the fixed-reward variant listed before it.
        ({"config": {}, "variants": [{"name": "fixed", "fixed_reward_of": "src"},
                                     {"name": "src", "preset": "AIRL + magic"}]},
         ["body", "variants", 1, "preset"]),
        ({"config": {}, "variants": [{"name": "src", "preset": "AIRL vanilla"},
                                     {"name": "fixed", "fixed_reward_of": "src", "demos": "all"}]},
         ["body", "variants", 1, "demos"]),
        ({"config": {}, "variants": [{"name": "src", "preset": "AIRL vanilla"},
                                     {"name": "fixed", "fixed_reward_of": "src",
                                      "config": {"iterations": 3}}]},
         ["body", "variants", 1, "config", "iterations"]),
        # 10 iterations with a checkpoint every 5: the learned reward is kept at 5 and 10 only.
        ({"config": {}, "iterations": 10,
          "variants": [{"name": "src", "preset": "AIRL vanilla", "config": {"checkpoint_every": 5}},
                       {"name": "fixed", "fixed_reward_of": "src", "reward_iteration": 7}]},
         ["body", "variants", 1, "reward_iteration"]),
        ({"config": {}, "iterations": 10,
          "variants": [{"name": "src", "preset": "AIRL vanilla", "config": {"checkpoint_every": 5}},
                       {"name": "fixed", "fixed_reward_of": "src", "reward_iteration": 15}]},
         ["body", "variants", 1, "reward_iteration"]),
    ]
    for change, loc in cases:
        response = client.post("/api/experiments", json={**base, **change})
        assert response.status_code == 422, (change, response.text)
        assert response.json()["detail"][0]["loc"] == loc, (change, response.json())
    assert client.get("/api/experiments").json() == []
    assert client.get("/api/runs").json()["count"] == 0
    message = client.post("/api/experiments", json={**base, **cases[-2][0]}).json()["detail"][0]["msg"]
    assert "reward_iteration 7" in message and "kept every 5 and at the last: 5, 10)" in message, message
    # Either checkpoint is fine, and the dry run lists the runs.
    for iteration in (5, 10):
        change = {"config": {}, "iterations": 10, "variants": [
            {"name": "src", "preset": "AIRL vanilla", "config": {"checkpoint_every": 5}},
            {"name": "fixed", "fixed_reward_of": "src", "reward_iteration": iteration}]}
        dry = client.post("/api/experiments?dry_run=true", json={**base, **change})
        assert dry.status_code == 200 and dry.json()["count"] == 4, dry.text


def test_launch_runs_and_report(env):
    client, store = env["client"], env["store"]
    plan = client.post("/api/experiments", params={"dry_run": True}, json=bc_experiment())
    assert plan.status_code == 200, plan.text
    assert plan.json()["count"] == 4 and client.get("/api/runs").json()["count"] == 0
    launched = client.post("/api/experiments", json=bc_experiment())
    assert launched.status_code == 201, launched.text
    experiment = launched.json()
    assert experiment["runs"] == 4 and experiment["status_counts"] == {"queued": 4}
    runs = client.get("/api/runs", params={"experiment": experiment["id"]}).json()["runs"]
    # Queued seed by seed (the queue runs in id order): a sweep stopped after two runs has
    # both variants on seed 0.
    assert [(r["variant"], r["seed"]) for r in sorted(runs, key=lambda r: r["id"])] == [
        ("lr 1e-3", 0), ("lr 1e-2", 0), ("lr 1e-3", 1), ("lr 1e-2", 1)]
    groups = {r["variant"]: r["group_id"] for r in runs}
    assert len(set(groups.values())) == 2  # one group per variant
    assert all(r["group_id"] == groups[r["variant"]] for r in runs)
    assert {r["config"]["lr"] for r in runs if r["variant"] == "lr 1e-2"} == {0.01}
    assert all(r["config"]["epochs"] == 2 and r["task_overrides"] == SHORT for r in runs)

    queued = client.get(f"/api/experiments/{experiment['id']}/report").json()
    # Nothing written yet and no worker: no pace, and the report says the sweep is stalled.
    assert {k: queued["progress"][k] for k in ("iterations_done", "iterations_total", "eta_s",
                                               "stalled")} == {
        "iterations_done": 0, "iterations_total": 8, "eta_s": None, "stalled": True}
    assert [(row["variant"], row["queued"], row["final_success_n"]) for row in queued["table"]] == [
        ("lr 1e-3", 2, 0), ("lr 1e-2", 2, 0)]

    assert env["work"]() == ["succeeded"] * 4
    report = client.get(f"/api/experiments/{experiment['id']}/report").json()
    assert report["experiment"]["status_counts"] == {"succeeded": 4}
    assert report["progress"]["iterations_done"] == 8 == report["progress"]["iterations_total"]
    assert report["progress"]["eta_s"] == 0.0 and not report["progress"]["stalled"]
    assert report["progress"]["iterations_in_window"] == 8  # written just now
    assert report["config_differences"]["keys"] == ["lr"]
    for group, row in zip(report["groups"], report["table"], strict=True):
        members = [r for r in runs if r["variant"] == group["variant"]]
        per_run = [store.runs.metrics(r["id"]) for r in members]
        assert group["curves"]["iteration"] == [1, 2] and group["curves"]["n"] == [2, 2]
        for k, it in enumerate((1, 2)):
            values = [rows[k]["success_rate"] for rows in per_run]
            assert rows_iteration(per_run, k) == it
            assert group["curves"]["success_rate_mean"][k] == pytest.approx(statistics.fmean(values))
            assert group["curves"]["success_rate_std"][k] == pytest.approx(statistics.pstdev(values))
        finals = [rows[-1]["success_rate"] for rows in per_run]
        assert row["succeeded"] == 2 and row["final_success_n"] == 2
        assert row["final_success_mean"] == pytest.approx(statistics.fmean(finals))
        reached = [next((r["iteration"] for r in rows if r["success_rate"] >= 0.8), None)
                   for rows in per_run]
        hits = [x for x in reached if x is not None]
        assert row["reached_80"] == f"{len(hits)}/2"
        # Two runs: the median needs both (one alone is "later than the other" for the other).
        assert row["iters_to_80_median"] == (statistics.median(hits) if len(hits) == 2 else None)
        assert row["iters_to_80_min"] == min(hits, default=None)
        assert row["wall_clock_s_mean"] == pytest.approx(
            statistics.fmean(rows[-1]["wall_time_s"] for rows in per_run))
    csv_text = client.get(f"/api/experiments/{experiment['id']}/report",
                          params={"format": "csv"}).text
    lines = csv_text.splitlines()
    assert lines[0].startswith("variant,task,kind,algo,preset,runs,") and len(lines) == 3
    # The shareable report: one HTML file with the table and the curves, plotly.js inlined
    # (it opens offline), never run as a page of ours.
    shared = client.get(f"/api/experiments/{experiment['id']}/report", params={"format": "html"})
    assert shared.status_code == 200 and shared.headers["content-type"].startswith("text/html")
    assert shared.headers["content-security-policy"] == "sandbox"
    page = shared.text
    assert "lr 1e-3" in page and "lr 1e-2" in page and experiment["name"] in page
    final = report["table"][0]["final_success_mean"]
    assert f"<td>{final:.3g}</td>" in page
    assert page.count("Plotly.newPlot") == 3  # success rate, return, final success: one task
    assert re.search(r"plotly\.js v\d", page)  # the library itself, inlined once
    assert not re.search(r'src="https?://', page)
    assert client.get("/api/experiments").json()[0]["id"] == experiment["id"]
    assert client.get("/api/experiments/987654").status_code == 404


def rows_iteration(per_run, k) -> int:
    (iteration,) = {rows[k]["iteration"] for rows in per_run}
    return iteration


def test_fixed_reward_from_an_airl_run_rest_and_experiment(env):
    """A finished AIRL run → POST fixed-reward → an NPG run on its frozen g; and the same
    inside an experiment, whose fixed-reward run waits for its source."""
    client, store = env["client"], env["store"]
    body = {"name": "table 5.1 tiny", "tasks": ["door"], "seeds": [0],
            "task_overrides": SHORT,
            "variants": [{"name": "masking", "preset": "AIRL + masking", "config": AIRL},
                         {"name": "fixed: masking", "fixed_reward_of": "masking",
                          "iterations": 2, "config": NPG, "thesis": {"door": 148.73}},
                         {"name": "control", "preset": "NPG", "iterations": 2, "config": NPG,
                          "return_figures": True}]}
    experiment = client.post("/api/experiments", json=body).json()
    source_id, control_id, fixed_id = experiment["run_ids"]  # training runs first
    assert store.runs.get(fixed_id).reward_of == {"run_id": source_id, "iteration": None}
    # While the source is running, its fixed-reward run is not claimable.
    claimed = store.runs.claim("probe", 30)
    assert claimed.id == source_id and store.runs.claim("probe-2", 30).id == control_id
    assert store.runs.claim("probe-3", 30) is None
    store.runs.release(source_id, "probe")
    store.runs.release(control_id, "probe-2")
    assert env["work"]() == ["succeeded", "succeeded", "succeeded"]

    fixed = client.get(f"/api/runs/{fixed_id}").json()
    assert fixed["algo"] == "npg" and fixed["status"] == "succeeded"
    reward_of = fixed["reward_of"]
    assert reward_of["run_id"] == source_id and reward_of["iteration"] == 2
    assert "masked" in reward_of["reward"] and reward_of["algo"] == "airl"
    # Its copy of the reward is the source's reward at its last checkpoint.
    copy = FrozenReward.from_bytes(store.runs.get_artifact(fixed_id, "fixed_reward")[0])
    at_end = FrozenReward.from_bytes(store.runs.get_artifact(source_id, "reward_model", 2)[0])
    for key, tensor in at_end.network.items():
        assert torch.equal(copy.network[key], tensor), key
    metrics = store.runs.metrics(fixed_id)
    assert [m["iteration"] for m in metrics] == [1, 2]
    assert all(m["return_mean"] is not None and m["learned_reward_mean"] is not None
               for m in metrics)
    report = client.get(f"/api/experiments/{experiment['id']}/report").json()
    (row,) = [r for r in report["table"] if r["kind"] == "fixed_reward"]
    # Table 5.1's figure: the mean over the iterations of the batch's best episode return;
    # beside it the best mean return (the sentence's other reading).
    assert row["fixed_reward_return_mean"] == pytest.approx(
        sum(m["return_max"] for m in metrics) / len(metrics))
    assert row["fixed_reward_best_mean_return_mean"] == pytest.approx(
        max(m["return_mean"] for m in metrics))
    assert row["thesis_value"] == 148.73 and row["reward_of_variant"] == "masking"
    assert row["fixed_reward_by_source"] == [{"run_id": source_id, "n": 1, "std": 0.0,
                                              "mean": row["fixed_reward_return_mean"]}]
    # The control on the task's own reward gets the same statistics; the AIRL row none.
    by_variant = {r["variant"]: r for r in report["table"]}
    control = store.runs.metrics(control_id)
    assert by_variant["control"]["kind"] == "train" and by_variant["control"]["fixed_reward_n"] == 1
    assert by_variant["control"]["fixed_reward_return_mean"] == pytest.approx(
        sum(m["return_max"] for m in control) / len(control))
    assert by_variant["masking"]["fixed_reward_n"] is None
    assert by_variant["control"]["fixed_reward_by_source"] is None
    assert by_variant["masking"]["fixed_reward_return_mean"] is None
    assert report["reward_maps"] is None  # maps are drawn for relocate only
    # What the fixed-reward variant trains on is among the differences between variants.
    differences = report["config_differences"]
    assert "reward_of.variant" in differences["keys"]
    values = {r["variant"]: r["values"] for r in differences["rows"]}
    assert values["fixed: masking"]["reward_of.variant"] == "masking"
    assert values["control"]["reward_of.variant"] is None

    # The run page reads both ends of it from one route: the source's checkpoints, and the
    # fixed-reward run's figures (the report's definitions, over its own metrics).
    as_source = client.get(f"/api/runs/{source_id}/fixed-reward").json()
    assert as_source["reward_iterations"] == [1, 2]
    as_fixed = client.get(f"/api/runs/{fixed_id}/fixed-reward").json()
    assert as_fixed["reward_iterations"] == [] and as_fixed["iterations"] == 2
    assert as_fixed["figure"] == pytest.approx(row["fixed_reward_return_mean"])
    assert as_fixed["best_mean_return"] == pytest.approx(row["fixed_reward_best_mean_return_mean"])
    assert client.get("/api/runs/999999/fixed-reward").status_code == 404
    # From the run page's route: an earlier checkpoint, two seeds.
    launched = client.post(f"/api/runs/{source_id}/fixed-reward",
                           json={"iteration": 1, "iterations": 1, "seeds": [3, 4], "config": NPG})
    assert launched.status_code == 201, launched.text
    new_ids = [r["id"] for r in launched.json()["runs"]]
    assert env["work"]() == ["succeeded", "succeeded"]
    for run_id in new_ids:
        record = store.runs.get(run_id)
        assert record.reward_of["iteration"] == 1 and record.reward_of["requested_iteration"] == 1
        assert record.seed in (3, 4) and len(store.runs.metrics(run_id)) == 1
    missing = client.post(f"/api/runs/{source_id}/fixed-reward", json={"iteration": 99})
    assert missing.status_code == 422 and missing.json()["detail"][0]["loc"] == ["body", "iteration"]
    assert "1, 2" in missing.json()["detail"][0]["msg"]
    not_irl = client.post(f"/api/runs/{fixed_id}/fixed-reward", json={})
    assert not_irl.status_code == 422 and not_irl.json()["detail"][0]["loc"] == ["path", "run_id"]
    env["fixed_source"] = source_id


def test_variant_seeds_and_fresh_policy_seeds_per_learned_reward(env):
    """A variant's own seeds replace the experiment's; a fixed-reward variant's seeds are the
    fresh policy's, each used on every source run (Table 5.1's figure rests on luck)."""
    body = {"name": "table 5.1 seeds", "tasks": ["door"], "seeds": [0, 1],
            "task_overrides": SHORT,
            "variants": [{"name": "masking", "preset": "AIRL + masking", "config": AIRL},
                         {"name": "fixed", "fixed_reward_of": "masking", "seeds": [5, 6, 7],
                          "iterations": 2, "config": NPG},
                         {"name": "fixed, paired", "fixed_reward_of": "masking",
                          "iterations": 2, "config": NPG},
                         {"name": "control", "preset": "NPG", "iterations": 2, "config": NPG,
                          "seeds": [2, 3, 4, 5], "return_figures": True}]}
    client, store = env["client"], env["store"]
    queued_before = client.get("/api/runs").json()["count"]
    plan = client.post("/api/experiments", params={"dry_run": True}, json=body)
    assert plan.status_code == 200, plan.text
    assert client.get("/api/runs").json()["count"] == queued_before
    runs = plan.json()["runs"]
    assert plan.json()["count"] == 2 + 6 + 2 + 4 == len(runs)
    seeds = {v: [(r["seed"], r["reward_source_seed"]) for r in runs if r["variant"] == v]
             for v in ("masking", "fixed", "fixed, paired", "control")}
    assert seeds["masking"] == [(0, None), (1, None)]
    assert sorted(seeds["control"]) == [(2, None), (3, None), (4, None), (5, None)]
    # Source by source, every policy seed on each; without seeds, one run per source seed.
    assert seeds["fixed"] == [(5, 0), (6, 0), (7, 0), (5, 1), (6, 1), (7, 1)]
    assert seeds["fixed, paired"] == [(0, 0), (1, 1)]
    assert all(r["fixed_reward_of"] == "masking" for r in runs if r["variant"].startswith("fixed"))
    # A source variant with seeds of its own, listed after the variants that use its reward.
    own = {**body, "variants": [{**body["variants"][1], "seeds": [5]}, body["variants"][2],
                                {**body["variants"][0], "seeds": [3, 4]}]}
    plan = client.post("/api/experiments", params={"dry_run": True}, json=own)
    assert plan.status_code == 200, plan.text
    pairs = [(r["variant"], r["seed"], r["reward_source_seed"]) for r in plan.json()["runs"]]
    assert pairs == [("masking", 3, None), ("masking", 4, None), ("fixed", 5, 3),
                     ("fixed, paired", 3, 3), ("fixed", 5, 4), ("fixed, paired", 4, 4)]
    # Policy seeds multiply the source's: 32 × 32 × 3 variants is more than one experiment.
    many = {**body, "seeds": list(range(32)), "variants": [body["variants"][0], *[
        {**body["variants"][1], "name": f"fixed {k}", "seeds": list(range(32))} for k in range(3)]]}
    response = client.post("/api/experiments", params={"dry_run": True}, json=many)
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "variants"]
    assert "3104 runs; at most 2560" in response.json()["detail"][0]["msg"]
    # Bad seeds a fixed-reward variant inherits are named where they are written.
    bad = {**own, "variants": [*own["variants"][:2], {**own["variants"][2], "seeds": [4, 4]}]}
    response = client.post("/api/experiments", params={"dry_run": True}, json=bad)
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["body", "variants", 2, "seeds"]
    # Launched, each fixed-reward run names the source run of its source seed.
    ids = client.post("/api/experiments", json=body).json()["run_ids"]
    try:
        records = [store.runs.get(i) for i in ids]
        source_of_seed = {r.seed: r.id for r in records if r.variant == "masking"}
        links = [(r.seed, r.reward_of["run_id"]) for r in records if r.variant == "fixed"]
        assert links == [(5, source_of_seed[0]), (6, source_of_seed[0]), (7, source_of_seed[0]),
                         (5, source_of_seed[1]), (6, source_of_seed[1]), (7, source_of_seed[1])]
    finally:  # the module's later tests run every queued run
        for run_id in ids:
            assert client.post(f"/api/runs/{run_id}/cancel").json()["status"] == "cancelled"


def test_a_fixed_reward_run_whose_source_was_cancelled_fails_naming_it(env):
    client, store = env["client"], env["store"]
    gail = {k: v for k, v in AIRL.items() if k != "disc_warmup_steps"}
    body = {"name": "cancelled source", "tasks": ["door"], "seeds": [7], "config": gail,
            "task_overrides": SHORT,
            "variants": [{"name": "gail", "preset": "GAIL"},
                         {"name": "fixed", "fixed_reward_of": "gail", "config": NPG}]}
    source_id, fixed_id = client.post("/api/experiments", json=body).json()["run_ids"]
    assert client.post(f"/api/runs/{source_id}/cancel").json()["status"] == "cancelled"
    assert env["work"]() == ["failed"]
    record = store.runs.get(fixed_id)
    assert record.status == "failed"
    assert f"source run {source_id} cancelled" in record.error


def test_plain_lines_print_returns_whole():
    # The report's and train's plain lines: a thesis value like 6125.23 at three significant
    # digits must not read "6.13e+03".
    from backend.commands import fmt_value

    assert [fmt_value(v, 3) for v in (6125.23, -229.22, 9.312, 0.68, 15739.4, None, 7)] == [
        "6125", "-229", "9.31", "0.68", "15739", "-", "7"]
    assert fmt_value(1.5e-5, 3) == "1.5e-05"


def test_median_iterations_counts_the_runs_that_never_got_there():
    # 2 runs of 8 reaching 90 % must not read "median 34": the other six are later than any.
    from backend.store.reports import median_iterations

    assert median_iterations([30, 38], 8) is None
    assert median_iterations([30, 38, 40, 44], 8) is None  # the 4th and 5th of 8: 44 and never
    assert median_iterations([30, 38, 40, 44, 50], 8) == 47.0
    assert median_iterations([41, 47, 51], 3) == 47.0 and median_iterations([74, 96], 3) == 96.0
    assert median_iterations([], 0) is None and median_iterations([], 3) is None
    with pytest.raises(ValueError, match="3 runs reached the threshold out of 2"):
        median_iterations([1, 2, 3], 2)


def _run_record(status: str, iteration: int, run_id: int = 1, iterations: int = 60,
                lease: float | None = None, checkpoint: int = -1):
    from backend.store.runs import RunRecord

    return RunRecord(id=run_id, name="r", algo="dapg", task="door", preset=None, config={},
                     task_overrides={}, demo_selector=None, demo_ids=[], seed=0,
                     group_id="g", status=status, backend="local", owner="o",
                     worker_id=None, lease_expires_at=lease, heartbeat_at=None, attempts=1,
                     cancel_requested=False, iterations=iterations, iteration=iteration,
                     checkpoint_iteration=checkpoint, best_success=None, last_success=None,
                     error=None, created_at="", started_at=None, finished_at=None,
                     updated_at=None)


def test_iterations_to_a_threshold_wait_for_a_run_still_under_way():
    """A run still running that has not reached 90 % yet is undecided, not "never": the
    table counts the runs that ended (a failed one that never got there does count)."""
    from backend.store.reports import _group_row

    def curve(*success):
        return [{"iteration": i, "success_rate": s} for i, s in enumerate(success, 1)]

    metrics = {1: curve(0.2, 0.5, 0.8, 0.9, 0.95), 2: curve(0.1, 0.3, 0.6, 0.7, 0.92),
               3: curve(0.0, 0.1), 4: curve(0.0, 0.1, 0.2)}
    runs = [_run_record("succeeded", 5, 1), _run_record("succeeded", 5, 2),
            _run_record("running", 2, 3), _run_record("failed", 3, 4)]
    row = _group_row({"name": "v"}, "door", runs, metrics)
    assert row["reached_90"] == "2/3" and row["iters_to_90_median"] == 5.0
    assert (row["iters_to_90_min"], row["iters_to_90_max"]) == (4, 5)
    assert row["reached_80"] == "2/3" and row["iters_to_80_median"] == 5.0  # 3, 5 and never
    # The same runs with the third counted as "never" (the old reading) had no median.
    ended = _group_row({"name": "v"}, "door", [*runs[:2], _run_record("failed", 2, 3), runs[3]],
                       metrics)
    assert ended["reached_90"] == "2/4" and ended["iters_to_90_median"] is None


def test_sweep_pace_is_taken_after_the_last_stall_and_gives_the_time_left():
    from backend.commands.experiments import progress_line
    from backend.store.reports import sweep_pace, sweep_progress

    now = 10_000.0
    # Two runs side by side, an iteration each every 30 s for 10 min, after a 20-minute stall
    # (no worker) that must not slow the pace: 2 × 120 per hour.
    recent = [now - 1900.0, now - 1850.0] + [now - 602.0 + 30.0 * k + d
                                             for k in range(21) for d in (0.0, 2.0)]
    per_hour, stalled = sweep_pace(recent, now)
    assert not stalled and per_hour == pytest.approx(3600.0 * 41 / 602.0)
    assert sweep_pace(recent, now + 603.0) == (None, True)  # nothing for 10 min: stalled
    assert sweep_pace([now - 5.0, now - 3.0], now) == (None, False)  # too short for a pace
    assert sweep_pace([], now) == (None, True)

    def run(status, iteration, iterations=60, lease=now + 60.0, checkpoint=-1):
        return _run_record(status, iteration, iterations=iterations, lease=lease,
                           checkpoint=checkpoint)
    # Done 60 + 20 + 7 (the failed run's 53 left never come); 60 + 60 + 7 + 60 in all.
    runs = [run("succeeded", 60), run("running", 20), run("failed", 7), run("queued", -1)]
    progress = sweep_progress(runs, recent, now)
    assert (progress["iterations_done"], progress["iterations_total"]) == (87, 187)
    assert progress["iterations_in_window"] == 42  # the two before the stall are older
    assert progress["eta_s"] == pytest.approx(3600.0 * 100 / per_hour)
    assert progress_line(progress) == (
        "87 of 187 iterations done; about 24 min left at the recent pace (245 per hour)")
    # An hour on, nothing written and the running run's lease ran out: stalled, and that run
    # counts from its checkpoint (15), not from the iterations it will redo.
    later = now + 3600.0
    lapsed = [*runs[:1], run("running", 20, lease=later - 1.0, checkpoint=15), *runs[2:]]
    stalled = sweep_progress(lapsed, recent, later)
    assert stalled["stalled"] and stalled["eta_s"] is None
    assert stalled["iterations_done"] == 82
    assert "is a worker running" in progress_line(stalled)
    # A live lease (a long first iteration under way) is not a stall, nothing written or not.
    alive = [*runs[:1], run("running", 20, lease=later + 60.0), *runs[2:]]
    assert not sweep_progress(alive, [], later)["stalled"]
    assert progress_line(sweep_progress(runs[:1], [], now)) == "60 of 60 iterations done"
    # Iterations 200 s apart: a 700 s silence is under 5 usual gaps (1000 s), so not a stall.
    slow = [now - 700.0 - 200.0 * k for k in range(8)]
    per_hour, stalled_now = sweep_pace(slow, now)
    assert not stalled_now and per_hour == pytest.approx(18.0)
    assert sweep_pace(slow, now + 301.0) == (None, True)


def test_cli_launch_list_report_and_fixed_reward(env, tmp_path, capsys):
    from backend.cli import main

    db = str(env["db"])
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(bc_experiment(name="cli sweep", seeds=[5])))
    assert main(["experiments", "launch", str(path), "--dry-run", "--db", db]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1]) == {
        "dry_run": True, "name": "cli sweep", "runs": 2}
    assert main(["experiments", "launch", str(path), "--db", db]) == 0
    launched = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert launched["runs"] == 2
    assert env["work"]() == ["succeeded", "succeeded"]
    assert main(["experiments", "list", "--db", db]) == 0
    listed = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert {"id": launched["experiment_id"], "name": "cli sweep", "runs": 2,
            "status_counts": {"succeeded": 2}} in listed
    assert main(["experiments", "report", str(launched["experiment_id"]), "--db", db]) == 0
    table = json.loads(capsys.readouterr().out.splitlines()[-1])["table"]
    assert [(r["variant"], r["succeeded"], r["final_success_n"]) for r in table] == [
        ("lr 1e-3", 1, 1), ("lr 1e-2", 1, 1)]
    shared = tmp_path / "report.html"
    report_argv = ["experiments", "report", str(launched["experiment_id"]), "--format", "html",
                   "-o", str(shared), "--db", db]
    assert main(report_argv) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["file"] == str(shared)
    assert "cli sweep" in shared.read_text() and "Plotly.newPlot" in shared.read_text()
    assert main(report_argv) == 2 and "exists" in capsys.readouterr().err  # never overwritten

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(bc_experiment(variants=[{"name": "x", "preset": "BC",
                                                       "config": {"lr": "fast"}}])))
    assert main(["experiments", "launch", str(bad), "--db", db]) == 2
    assert "variants.0.config.lr" in capsys.readouterr().err

    source = env.get("fixed_source")
    if source is None:
        pytest.skip("needs the AIRL run of test_fixed_reward_from_an_airl_run_rest_and_experiment")
    assert main(["train", "--fixed-reward-of", str(source), "--iterations", "1", "--seed", "2",
                 "--envs", "3", *[f"--set={k}={v}" for k, v in NPG.items()], "--db", db]) == 0
    out = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert out["source_run_id"] == source and out["reward_iteration"] == 2
    assert math.isfinite(out["true_return_max"])
    (metric,) = env["store"].runs.metrics(out["run_id"])  # one iteration
    assert out["table_5_1_figure"] == pytest.approx(metric["return_max"])
    assert out["true_return_max"] == pytest.approx(metric["return_mean"])
    record = env["store"].runs.get(out["run_id"])
    assert record.status == "succeeded" and record.reward_of["run_id"] == source
    assert main(["train", "--fixed-reward-of", str(out["run_id"]), "--db", db]) == 2
    assert "learns no reward" in capsys.readouterr().err


def _add_demos(store: Store, task_name: str, source: str, n: int = 1,
               tags: tuple[str, ...] = ()) -> None:
    from backend.learn.networks import GaussianMLPPolicy
    from backend.sim import tasks
    from backend.sim.sampler import SerialSampler

    task = tasks.load(task_name, horizon=5)
    policy = GaussianMLPPolicy(task.obs_dim, task.act_dim, seed=1)
    for traj in SerialSampler(task).sample(policy.snapshot(), n, seed=3):
        store.demos.add(traj, DemoMeta(task=task_name, source=source, demonstrator="test",
                                       tags=list(tags)))


def _runs_per_task(spec: dict, variant: dict) -> int:
    """A variant's runs per task: its seeds (or the experiment's); a fixed-reward variant's
    policy seeds on each of its source's runs, or one per source run."""
    source = {v["name"]: v for v in spec["variants"]}.get(variant.get("fixed_reward_of"))
    if source is None:
        return len(variant.get("seeds") or spec["seeds"])
    return (len(source.get("seeds") or spec["seeds"])
            * (len(variant["seeds"]) if variant.get("seeds") else 1))


def test_shipped_experiment_files_validate(tmp_path):
    """Every file in experiments/ is accepted by the API's dry run (nothing queued) on a
    database with demos of each source they select."""
    db = tmp_path / "shipped.sqlite"
    store = Store.open(db)
    for task_name in ("relocate", "hammer", "pen"):
        _add_demos(store, task_name, "policy")
    _add_demos(store, "door", "import")
    _add_demos(store, "door", "replay")
    for seed in (7, 8):  # `dexstudio demonstrate --seed S --tag recordings-seedS`
        _add_demos(store, "relocate", "synthetic", tags=(f"recordings-seed{seed}",))
    files = sorted(experiments_dir().glob("*.json"))
    assert len(files) >= 6
    with TestClient(create_app(Settings(db=db, auth=False, workers=0))) as client:
        listed = {f["file"]: f for f in client.get("/api/experiments/files").json()}
        assert set(listed) == {p.name for p in files}
        for path in files:
            spec = json.loads(Path(path).read_text())
            response = client.post("/api/experiments", params={"dry_run": True}, json=spec)
            assert response.status_code == 200, (path.name, response.text)
            plan = response.json()
            assert plan["count"] == len(spec["tasks"]) * sum(
                _runs_per_task(spec, v) for v in spec["variants"])
            assert listed[path.name]["name"] == spec["name"]
        table = json.loads((experiments_dir() / "table-5.1-fixed-reward.json").read_text())
        thesis = {v["name"]: v["thesis"] for v in table["variants"] if "thesis" in v}
        assert thesis["fixed reward: vanilla AIRL"] == {"relocate": -2.03, "hammer": -229.22}
        assert thesis["fixed reward: ours with noise samples"] == {"relocate": 186.35,
                                                                    "hammer": 6125.23}
        assert client.get("/api/runs").json()["count"] == 0
        # The largest shipped sweep fits the default per-token queue cap: launchable from the
        # dashboard, not only from the CLI (which has no cap).
        launched = client.post("/api/experiments", json=table)
        assert launched.status_code == 201, launched.text
        assert len(launched.json()["run_ids"]) == 68
    store.close()


def test_an_unreadable_experiment_file_is_skipped_not_a_500(tmp_path, monkeypatch, caplog):
    folder = tmp_path / "experiments"
    folder.mkdir()
    (folder / "good.json").write_text(json.dumps(bc_experiment()))
    (folder / "broken.json").write_text('{"name": "half')
    (folder / "list.json").write_text("[1, 2]")
    (folder / "null.json").write_text('{"name": "x", "description": null}')
    monkeypatch.setenv("DEXSTUDIO_EXPERIMENTS", str(folder))
    with TestClient(create_app(Settings(db=tmp_path / "f.sqlite", auth=False, workers=0))) as client:
        response = client.get("/api/experiments/files")
    assert response.status_code == 200
    assert [f["file"] for f in response.json()] == ["good.json"]
    assert all(name in caplog.text for name in ("broken.json", "list.json", "null.json"))


@pytest.mark.server
def test_benchmark_runs_an_experiment_to_the_end_and_reuses_it(env, tmp_path):
    """benchmarks/experiments.py with its own worker process: the table is its last line;
    a second call finds the same experiment finished and queues nothing."""
    import subprocess
    import sys

    from tests.helpers.server import REPO

    path = tmp_path / "bench.json"
    path.write_text(json.dumps(bc_experiment(name="bench sweep", iterations=1)))

    def bench() -> dict:
        proc = subprocess.run([sys.executable, "benchmarks/experiments.py", str(path), "--db",
                               str(env["db"]), "--every", "5"], cwd=REPO, capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return json.loads(proc.stdout.strip().splitlines()[-1])

    first = bench()
    assert [(r["variant"], r["succeeded"], r["final_success_n"]) for r in first["table"]] == [
        ("lr 1e-3", 2, 2), ("lr 1e-2", 2, 2)]
    runs_before = env["store"].runs.list()
    second = bench()
    assert second == first and len(env["store"].runs.list()) == len(runs_before)
    # An experiment stored before a field was added (here: variants' `seeds`) is still the
    # same experiment: the call continues it instead of queuing a copy.
    (record,) = env["store"].experiments.find("bench sweep")
    older = {**record.spec, "variants": [{k: v for k, v in variant.items() if k != "seeds"}
                                         for variant in record.spec["variants"]]}
    with env["store"].database.write() as db:
        db.execute("UPDATE experiments SET spec = ? WHERE id = ?", [json.dumps(older), record.id])
    assert "seeds" not in env["store"].experiments.get(record.id).spec["variants"][0]
    assert bench() == first and len(env["store"].runs.list()) == len(runs_before)
    assert first["complete"] is True

    # Stopped early, the last line is still the table (so far), marked incomplete, exit 1.
    import sqlite3

    copy = tmp_path / "copy.sqlite"
    with sqlite3.connect(env["db"]) as src, sqlite3.connect(copy) as dst:
        src.backup(dst)
    path.write_text(json.dumps(bc_experiment(name="cut short", iterations=1)))
    proc = subprocess.run([sys.executable, "benchmarks/experiments.py", str(path), "--db",
                           str(copy), "--timeout", "0"], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 1 and "not finished after 0" in proc.stderr, proc.stderr[-3000:]
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last["complete"] is False and [r["variant"] for r in last["table"]] == [
        "lr 1e-3", "lr 1e-2"]
    assert all(r["runs"] == 2 for r in last["table"])


def test_table_5_1_figures_tell_the_luckiest_episode_from_the_best_batch():
    from backend.core.figures import best_mean_return, fixed_reward_figure
    rows = [{"return_max": 10.0, "return_mean": -5.0}, {"return_max": 30.0, "return_mean": -7.0},
            {"return_max": None, "return_mean": None}]
    # The figure averages each batch's best episode; the other reading keeps the best mean.
    assert fixed_reward_figure(rows) == pytest.approx(20.0)
    assert best_mean_return(rows) == pytest.approx(-5.0)
    assert fixed_reward_figure([]) is None and best_mean_return([{"return_mean": None}]) is None


def test_reward_maps_compare_each_variants_most_advanced_run():
    """A seed that failed at iteration 10 must not hold the side-by-side maps at iteration 10
    once the variant's other seeds have maps at 100."""
    from types import SimpleNamespace

    from backend.store.reports import _reward_maps

    maps = {1: [5, 10], 2: [5, 10, 50, 100], 3: [5, 10, 50, 100], 4: [5, 10, 50]}
    store = SimpleNamespace(runs=SimpleNamespace(
        artifact_iterations=lambda run_id, kind: maps.get(run_id, [])))
    groups = [{"variant": "vanilla", "task": "relocate", "algo": "airl", "kind": "train",
               "runs": [{"id": 1}, {"id": 2}, {"id": 3}]},  # seed order; run 1 failed early
              {"variant": "masking", "task": "relocate", "algo": "airl", "kind": "train",
               "runs": [{"id": 5}, {"id": 4}]},  # run 5: no maps yet
              {"variant": "fixed", "task": "relocate", "algo": "npg", "kind": "fixed_reward",
               "runs": [{"id": 6}]}]
    chosen = _reward_maps(store, groups)
    assert chosen["iteration"] == 50
    assert [(r["variant"], r["run_id"], r["iteration"]) for r in chosen["runs"]] == [
        ("vanilla", 2, 50), ("masking", 4, 50)]


def test_a_running_source_offers_only_the_rewards_it_keeps(env):
    """While an AIRL run trains, a fixed-reward run may take a checkpoint's reward that it has
    kept (reward_model), and starts at once; a bare checkpoint is refused, since the next
    one replaces it before the new run could copy it."""
    client, store = env["client"], env["store"]
    launched = client.post("/api/runs", json={"preset": "AIRL vanilla", "task": "door",
                                              "task_overrides": SHORT, "config": AIRL,
                                              "seeds": [7]})
    source = launched.json()["runs"][0]["id"]
    assert store.runs.claim("probe", 30).id == source
    store.runs.save_checkpoint(source, "probe", 1, b"state-1", 30)
    refused = client.post(f"/api/runs/{source}/fixed-reward", json={"iteration": 1})
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "iteration"]
    assert "is running and keeps its learned reward at no iteration yet, not at 1" in \
        refused.json()["detail"][0]["msg"]
    store.runs.put_artifact(source, "probe", "reward_model", 1, b"g-1", {}, 30)
    accepted = client.post(f"/api/runs/{source}/fixed-reward",
                           json={"iteration": 1, "iterations": 1, "config": NPG})
    assert accepted.status_code == 201, accepted.text
    fixed = accepted.json()["runs"][0]["id"]
    assert store.runs.claim("probe-2", 30).id == fixed  # while its source still runs
    for run_id, holder in ((fixed, "probe-2"), (source, "probe")):
        store.runs.finish(run_id, holder, "cancelled")
