"""The take's quality report: its verdicts on takes with known defects, the store computing it
at save (and again on demand), the quality: selector, REST and the CLI."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.cli import main as dexstudio
from backend.core.config import Settings
from backend.core.trajectory import Trajectory
from backend.sim.quality import take_quality
from backend.sim.tasks import task_class
from backend.store import DemoMeta, DemoValidationError, Store


def relocate_take(*, reach_step: int = 40, goal: tuple[int, int] | None = (80, 200),
                  keypoint_hold: int = 0, shake: float = 0.0, seed: int = 0) -> Trajectory:
    """A relocate take of 200 steps: the palm reaches the ball at `reach_step`, the goal
    holds on steps [start, stop) of `goal`; `keypoint_hold` steps of repeated tracker frames."""
    task = task_class("relocate")
    obs = np.zeros((200, task.obs_dim))
    field = task.obs_fields["palm_to_object"]
    obs[:, field.start] = np.where(np.arange(200) < reach_step, 0.3, 0.02)
    flags = np.zeros(200, dtype=bool)
    if goal is not None:
        flags[goal[0]:goal[1]] = True
    keypoints = np.random.default_rng(0).normal(size=(200, 21, 3))
    if keypoint_hold:
        keypoints[100:100 + keypoint_hold] = keypoints[100]
    actions = np.random.default_rng(seed).normal(scale=shake, size=(200, 30))
    return Trajectory(task="relocate", observations=obs, actions=actions,
                      rewards=np.zeros(200), goal_achieved=flags, keypoints=keypoints)


def test_verdicts_on_takes_with_known_defects():
    good = take_quality(relocate_take())
    assert (good["verdict"], good["reach_step"], good["goal_steps"]) == ("good", 40, 120)
    assert good["summary"] == "good for training" and good["steps_lost_at_end"] == 0
    assert all(c["ok"] is not False for c in good["checks"])

    dropped = take_quality(relocate_take(goal=(80, 160)))  # let go 40 steps before the end
    assert dropped["verdict"] == "trim" and dropped["steps_lost_at_end"] == 40
    assert "trim: the goal was lost in the last 40 steps" in dropped["summary"]
    hold = next(c for c in dropped["checks"] if c["check"] == "hold")
    assert hold["ok"] is False and "0.40 s before the end" in hold["text"]

    short = take_quality(relocate_take(goal=(80, 95)))  # 15 goal steps: not a success
    assert short["verdict"] == "re-record" and "held only 15 steps" in short["summary"]
    never = take_quality(relocate_take(goal=None))
    assert never["verdict"] == "re-record" and "never reached" in never["summary"]

    late = take_quality(relocate_take(reach_step=150, goal=(160, 200)))
    reach = next(c for c in late["checks"] if c["check"] == "reach")
    assert late["verdict"] == "good" and reach["ok"] is False and "1.50 s" in reach["text"]

    lost_tracking = take_quality(relocate_take(keypoint_hold=30))
    tracking = next(c for c in lost_tracking["checks"] if c["check"] == "tracking")
    assert lost_tracking["dropout_steps"] == 29 and tracking["ok"] is False
    json.dumps(good)  # JSON-ready, what the store keeps


def test_jitter_is_judged_against_the_stored_demos_like_it(tmp_path):
    """Five steady takes make the task's typical; a take shaking five times as much is
    flagged against it, a steady one is not; with fewer demos behind it, no verdict."""
    store = Store.open(tmp_path / "j.sqlite")
    meta = DemoMeta(task="relocate", source="synthetic", demonstrator="j")
    first = store.demos.add(relocate_take(shake=0.01, seed=1), meta)
    early = next(c for c in store.demos.get(first).quality["checks"] if c["check"] == "jitter")
    assert early["ok"] is None and "no typical yet" in early["text"]
    for seed in range(2, 6):
        store.demos.add(relocate_take(shake=0.01, seed=seed), meta)
    typical, n = store.demos.typical_jitter("relocate", "position", "synthetic")
    # x[t+1] - 2x[t] + x[t-1] of white noise: std √6·σ, mean absolute value √6·σ·√(2/π).
    assert n == 5 and typical == pytest.approx(0.01 * np.sqrt(6) * np.sqrt(2 / np.pi), rel=0.1)
    shaky = store.demos.get(store.demos.add(relocate_take(shake=0.05, seed=9), meta)).quality
    jitter = next(c for c in shaky["checks"] if c["check"] == "jitter")
    assert jitter["ok"] is False and re.search(r"[45]\.\d× this task's typical", jitter["text"])
    assert shaky["verdict"] == "good"  # a warning with a hint, not a reason to re-record
    steady = store.demos.get(store.demos.add(relocate_take(shake=0.01, seed=10), meta)).quality
    assert next(c for c in steady["checks"] if c["check"] == "jitter")["ok"] is True
    # Policy-made demos of the same task are another kind: they do not set this typical.
    assert store.demos.typical_jitter("relocate", "position", "policy") is None
    store.close()


def test_the_store_keeps_the_report_and_selects_by_verdict(tmp_path, capsys):
    db = tmp_path / "q.sqlite"
    store = Store.open(db)
    ids = [store.demos.add(t, DemoMeta(task="relocate", source="synthetic", demonstrator="q"))
           for t in (relocate_take(), relocate_take(goal=(80, 160)), relocate_take(goal=None))]
    assert [store.demos.get(i).quality["verdict"] for i in ids] == ["good", "trim", "re-record"]
    assert store.demos.select("relocate", "quality:good") == [ids[0]]
    assert store.demos.select("relocate", "quality:trim+success") == [ids[1]]
    with pytest.raises(DemoValidationError, match="unknown quality verdict 'great'"):
        store.demos.select("relocate", "quality:great")
    # A demo stored before reports existed has none until they are recomputed.
    with store.database.write() as handle:
        handle.conn.execute("UPDATE demos SET quality = NULL WHERE id = ?", [ids[2]])
    assert store.demos.get(ids[2]).quality is None
    store.close()
    assert dexstudio(["demos", "quality", "--db", str(db)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[-1]) == {"demos": 3, "computed": 1,
                                     "verdicts": {"good": 1, "trim": 1, "re-record": 1}}
    assert "trim: the goal was lost in the last 40 steps" in lines[1]
    reopened = Store.open(db)
    assert reopened.demos.get(ids[2]).quality["verdict"] == "re-record"
    with TestClient(create_app(Settings(db=db, auth=False, workers=0))) as client:
        page = client.get("/api/demos", params={"verdict": "trim"}).json()
        assert [d["id"] for d in page["demos"]] == [ids[1]]
        assert page["demos"][0]["quality"]["checks"][0]["check"] == "success"
        assert client.get("/api/demos", params={"verdict": "great"}).status_code == 422
    reopened.close()
