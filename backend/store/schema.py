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
        "source": str,  # import | studio | stream | webcam | teleop | synthetic | retarget | policy | replay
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



def _v2_runs(db: sqlite_utils.Database) -> None:
    db["runs"].create({
        "id": int,
        "name": str,
        "algo": str,
        "task": str,
        "preset": str,
        "config": str,  # JSON of the algorithm's config (its to_dict)
        "task_overrides": str,  # JSON of TaskConfig overrides (e.g. horizon)
        "demo_selector": str,
        "demo_ids": str,  # JSON list, resolved at launch
        "seed": int,
        "group_id": str,  # seeds of one launch share a group
        "status": str,  # queued | running | succeeded | failed | cancelled
        "backend": str,  # any | local | ray | external (recorded by a client, never claimed)
        "owner": str,  # token name that launched it
        "worker_id": str,
        "lease_expires_at": float,  # unix time; a running run past it is reclaimed
        "heartbeat_at": float,
        "attempts": int,
        "cancel_requested": int,
        "iterations": int,  # configured number of iterations
        "iteration": int,  # last completed iteration (-1: none)
        "checkpoint_iteration": int,  # iteration of the stored checkpoint (-1: none)
        "best_success": float,
        "last_success": float,
        "error": str,
        "created_at": str,
        "started_at": str,
        "finished_at": str,
        "updated_at": str,
    }, pk="id", not_null={"algo", "task", "config", "status", "created_at"})
    db["runs"].create_index(["status", "id"])
    db["runs"].create_index(["group_id"])
    db["run_metrics"].create({"run_id": int, "iteration": int, "data": str, "created_at": float},
                             pk=("run_id", "iteration"), foreign_keys=[("run_id", "runs", "id")])
    # checkpoint (latest only), policy_final, policy_best, reward_map (one per iteration)
    db["run_artifacts"].create({"run_id": int, "kind": str, "iteration": int, "data": bytes,
                                "meta": str, "created_at": str},
                               pk=("run_id", "kind", "iteration"),
                               foreign_keys=[("run_id", "runs", "id")])
    db["run_logs"].create({"id": int, "run_id": int, "ts": float, "level": str, "message": str},
                          pk="id", foreign_keys=[("run_id", "runs", "id")])
    db["run_logs"].create_index(["run_id", "id"])
    for table in ("run_metrics", "run_artifacts", "run_logs"):
        db.execute(f"""CREATE TRIGGER {table}_cascade AFTER DELETE ON runs
                       BEGIN DELETE FROM {table} WHERE run_id = OLD.id; END""")



def _v3_tokens(db: sqlite_utils.Database) -> None:
    db["tokens"].create({
        "id": int,
        "name": str,
        "role": str,  # demonstrator | researcher | admin
        "token_hash": str,  # SHA-256 hex of the token (tokens are 256-bit random: no KDF needed)
        "prefix": str,  # first characters, to recognise a token in listings
        "created_at": str,
        "last_used_at": str,
        "revoked_at": str,
        "auto": int,  # created by `serve` for its login link
    }, pk="id", not_null={"name", "role", "token_hash", "created_at"})
    db["tokens"].create_index(["token_hash"], unique=True)


def _v4_run_tags_notes(db: sqlite_utils.Database) -> None:
    # Runs get what demos have (tags to filter, notes to explain); runs recorded by a
    # researcher's own script (backend "external") need nothing else.
    db["runs"].add_column("tags", str)  # JSON list
    db["runs"].add_column("notes", str)


def _v5_experiments(db: sqlite_utils.Database) -> None:
    # An experiment is a named sweep whose runs are ordinary queued runs (so it survives
    # worker and server restarts); the runs say which experiment and variant they belong to.
    db["experiments"].create({
        "id": int,
        "name": str,
        "spec": str,  # JSON of the experiment file as launched
        "owner": str,  # token name that launched it
        "created_at": str,
    }, pk="id", not_null={"name", "spec", "created_at"})
    db["runs"].add_column("experiment_id", int)
    db["runs"].add_column("variant", str)  # the experiment variant's name
    # Fixed-reward runs (thesis 5.7): JSON {"run_id", "iteration", ...} of the AIRL/GAIL run
    # whose frozen learned reward the run trains on; a run waits in the queue until that
    # source run has finished.
    db["runs"].add_column("reward_of", str)
    db["runs"].create_index(["experiment_id"])


def _v6_datasets(db: sqlite_utils.Database) -> None:
    # Named, versioned, immutable demo sets (backend/store/datasets.py); dataset_demos makes
    # "which datasets hold this demo" (refusing its deletion) one indexed look-up.
    db["datasets"].create({
        "id": int,
        "name": str,
        "version": int,
        "task": str,
        "demo_ids": str,  # JSON list, id order
        "content_hash": str,  # sha256 over ids, array digests and training metadata
        "selector": str,  # what chose the demos
        "description": str,
        "owner": str,
        "created_at": str,
    }, pk="id", not_null={"name", "version", "task", "demo_ids", "content_hash", "created_at"})
    db["datasets"].create_index(["name", "version"], unique=True)
    db["dataset_demos"].create({"dataset_id": int, "demo_id": int},
                               pk=("dataset_id", "demo_id"),
                               foreign_keys=[("dataset_id", "datasets", "id")])
    db["dataset_demos"].create_index(["demo_id"])


def _v7_demo_quality(db: sqlite_utils.Database) -> None:
    # The take's quality report (backend/sim/quality.py), JSON, computed when it is saved;
    # demos stored before have NULL until `dexstudio demos quality --recompute`.
    db["demos"].add_column("quality", str)


def _v8_demo_labels(db: sqlite_utils.Database) -> None:
    # A demonstrator's or researcher's rating of a take (1-5), and every change of a demo's
    # labels or derivation (trims) in order: who, when, what.
    db["demos"].add_column("rating", int)
    db["demo_history"].create({"id": int, "demo_id": int, "at": str, "who": str,
                               "change": str},  # JSON {"field": [old, new]} or {"trimmed_to": id}
                              pk="id", not_null={"demo_id", "at", "change"})
    db["demo_history"].create_index(["demo_id"])


MIGRATIONS = [_v1_demos, _v2_runs, _v3_tokens, _v4_run_tags_notes, _v5_experiments,
              _v6_datasets, _v7_demo_quality, _v8_demo_labels]
