"""The database schema as an ordered list of migrations (PRAGMA user_version = how many ran).

Append new migrations; never edit one that has shipped. Each runs inside the BEGIN IMMEDIATE
transaction of `Database._migrate`, so a crash mid-migration leaves the old schema intact.
"""

from __future__ import annotations

import sqlite_utils


def _v1_demos(db: sqlite_utils.Database) -> None:
    db["demos"].create({
        "id": int,
        "task": str,
        "demonstrator": str,
        "source": str,  # import | studio | stream | synthetic | retarget | policy | teleop
        "control_mode": str,  # position | velocity
        "pso_enabled": int,
        "pso_settings": str,  # JSON
        "pso_steps": int,  # steps on which PSO refined the action
        "length": int,
        "obs_dim": int,
        "act_dim": int,
        "success": int,  # NULL when unknown
        "success_steps": int,
        "score": float,
        "has_keypoints": int,
        "init_state": str,  # JSON of the DAPG init_state_dict
        "tags": str,  # JSON list
        "notes": str,
        "extra": str,  # JSON object
        "created_at": str,  # ISO 8601 UTC
    }, pk="id", not_null={"task", "source", "length", "created_at"})
    db["demos"].create_index(["task", "created_at"])
    db["demos"].create_index(["demonstrator"])
    # Arrays live in their own table so that listing demos never reads blobs.
    db["demo_data"].create({"demo_id": int, "arrays": bytes, "sha256": str}, pk="demo_id",
                           foreign_keys=[("demo_id", "demos", "id")])
    db.execute("""CREATE TRIGGER demo_data_cascade AFTER DELETE ON demos
                  BEGIN DELETE FROM demo_data WHERE demo_id = OLD.id; END""")
    db["demonstrators"].create({"name": str, "calibration": str, "created_at": str,
                                "updated_at": str}, pk="name")


MIGRATIONS = [_v1_demos]
