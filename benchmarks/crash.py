"""Crash safety, repeated: SIGKILL the real API process mid-upload and mid-save `--kills` times.

Each round (see `tests/helpers/crash.py`) starts `dexstudio serve` on the same database (the
restart after the previous kill), checks that it serves and opens a studio session, then runs
two uploaders (8-demo NPZ imports, each with a unique tag), a studio recorder that saves
episodes, and a slow multipart upload that never finishes, and SIGKILLs the server's process
group after a random delay. The database is then checked: `PRAGMA integrity_check`, every demo
row with its arrays (checksum and length), no partial import, every acknowledged import and
save present.

Last line JSON: {"kills", "integrity_ok", "partial_rows", "acknowledged_lost",
"acknowledged_imports", "acknowledged_saves", "committed_unacknowledged", "in_flight_at_kill",
"restart_s_max", "restart_ok"}; integrity_ok counts the rounds whose check passed.

    python benchmarks/crash.py [--kills 20] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.store import Store  # noqa: E402
from backend.store.transfer import export_demos, import_demos  # noqa: E402
from tests.helpers.crash import crash_round, final_restart  # noqa: E402

DOOR = REPO.parent / "shared" / "data" / "dapg" / "door-v0_demos.pickle"
DEMOS_PER_UPLOAD = 8


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-delay", type=float, default=0.3, help="earliest kill, s after load")
    parser.add_argument("--max-delay", type=float, default=3.0, help="latest kill, s after load")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Store.open(Path(tmp) / "scratch.sqlite")
        ids = import_demos(scratch, DOOR.read_bytes(), "dapg", "door")
        upload = export_demos(scratch, ids[:DEMOS_PER_UPLOAD], "npz")
        scratch.close()
        db = Path(tmp) / "crash.sqlite"
        store = Store.open(db)
        token = store.tokens.create("crash", "admin")[0]
        store.close()
        rounds = []
        for number in range(args.kills):
            result = crash_round(db, token, upload, DEMOS_PER_UPLOAD,
                                 rng.uniform(args.min_delay, args.max_delay))
            rounds.append(result)
            print(f"kill {number + 1:>2}/{args.kills} after {result.kill_after_s:.2f} s: "
                  f"integrity {result.integrity}, {result.acknowledged_imports} imports + "
                  f"{result.acknowledged_saves} saves acknowledged, {result.in_flight_at_kill} "
                  f"in flight, lost {len(result.acknowledged_lost)}, partial "
                  f"{len(result.partial_imports)}, restart {result.restart_s:.1f} s"
                  + ("" if result.ok else f"  PROBLEM {result.to_dict()}"), flush=True)
        restart_ok = final_restart(db, token)
        demos = Store.open(db).demos.count()
    partial = sum(len(r.partial_imports) + len(r.problems.get("demos_without_arrays", []))
                  + len(r.problems.get("length_mismatches", [])) for r in rounds)
    summary = {
        "kills": len(rounds),
        "integrity_ok": sum(r.integrity == "ok" and r.check_ok for r in rounds),
        "partial_rows": partial,
        "acknowledged_lost": sum(len(r.acknowledged_lost) for r in rounds),
        "acknowledged_imports": sum(r.acknowledged_imports for r in rounds),
        "acknowledged_saves": sum(r.acknowledged_saves for r in rounds),
        "committed_unacknowledged": sum(r.committed_unacknowledged for r in rounds),
        "in_flight_at_kill": sum(r.in_flight_at_kill for r in rounds),
        "restart_s_max": round(max(r.restart_s for r in rounds), 2),
        "restart_ok": restart_ok and all(r.studio_after_restart for r in rounds),
        "demos_stored": demos,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
