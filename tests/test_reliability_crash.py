"""SIGKILL of the real API process mid-upload and mid-save, three times: the database passes
`PRAGMA integrity_check`, no demo is partial, every acknowledged demo is there, and the server
restarts cleanly with working studio sessions. (`benchmarks/crash.py` repeats this ≥ 20 times.)
"""

from __future__ import annotations

import random

import pytest

from backend.store import Store
from backend.store.transfer import export_demos, import_demos
from tests.conftest import DOOR_DEMOS, require_shared
from tests.helpers.crash import crash_round, final_restart
from tests.helpers.server import dexstudio, last_json

pytestmark = pytest.mark.server  # CLI, server and worker subprocesses

DEMOS_PER_UPLOAD = 8


@pytest.mark.slow
def test_sigkill_mid_upload_and_mid_save_loses_nothing_acknowledged(tmp_path):
    scratch = Store.open(tmp_path / "scratch.sqlite")
    ids = import_demos(scratch, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door")
    upload = export_demos(scratch, ids[:DEMOS_PER_UPLOAD], "npz")
    scratch.close()
    db = tmp_path / "crash.sqlite"
    store = Store.open(db)
    token = store.tokens.create("crash", "admin")[0]
    store.close()
    rng = random.Random(8)
    rounds = [crash_round(db, token, upload, DEMOS_PER_UPLOAD, rng.uniform(1.0, 2.5))
              for _ in range(3)]
    for number, result in enumerate(rounds):
        assert result.integrity == "ok", (number, result.to_dict())
        assert result.check_ok, (number, result.problems)
        assert not result.partial_imports, (number, result.partial_imports)
        assert not result.acknowledged_lost, (number, result.acknowledged_lost)
        assert result.studio_after_restart, number
        assert result.slow_upload_bytes_sent > 0 and result.in_flight_at_kill >= 1, result.to_dict()
    # The load really ran: imports and studio saves were acknowledged before the kills.
    assert sum(r.acknowledged_imports for r in rounds) >= 2
    assert sum(r.acknowledged_saves for r in rounds) >= 2
    assert final_restart(db, token)
    report = last_json(dexstudio("db", "check", db=db))
    assert report["ok"] and report["integrity"] == "ok" and report["demos"] > 0
