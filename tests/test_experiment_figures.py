"""Runs filed as an experiment after the fact (`experiments collect`), the thesis scorecard
computed from such stored runs (`experiments scorecard`), and a report's figures
as image files (`experiments report ID --format svg|png -o DIR`, drawn by Kaleido in the
Debian Chromium) with figures.json naming the experiment, database and commit.

The runs here are recorded through the store's own client calls (create_recorded,
add_metrics, finish: what `dexstudio train` writes) with made-up metric curves, so that the
report's figures can be checked against numbers known in advance."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from backend.cli import main
from backend.store import RunSpec, Store
from backend.store.report_figures import report_figures
from backend.store.reports import experiment_report
from tests.conftest import REPO

#: (variant, seed) → the success rate per iteration of a made-up run.
CURVES = {("A", 0): [0.0, 0.4, 0.8], ("A", 1): [0.2, 0.6, 1.0],
          ("B", 0): [0.0, 0.0, 0.2], ("B", 1): [0.0, 0.2, 0.4]}


def recorded_run(store: Store, seed: int, successes: list[float], *, name: str) -> int:
    spec = RunSpec(algo="dapg", task="door", config={"iterations": 3}, seed=seed, demo_ids=[],
                   iterations=len(successes), group_id=f"g-{name}", preset="DAPG", name=name,
                   owner="cli")
    run_id = store.runs.create_recorded(spec, "tester", 60.0)
    for i, success in enumerate(successes, start=1):
        store.runs.add_metrics(run_id, "tester", i, {
            "iteration": i, "success_rate": success, "return_mean": 100.0 * success,
            "wall_time_s": 10.0 * i}, 60.0)
    store.runs.finish(run_id, "tester", "succeeded")
    return run_id


@pytest.fixture
def db(tmp_path):
    path = tmp_path / "runs.sqlite"
    store = Store.open(path)
    ids = {key: recorded_run(store, key[1], curve, name=f"{key[0]}-{key[1]}")
           for key, curve in CURVES.items()}
    store.close()
    return path, ids


def run_cli(capsys, *args: str) -> tuple[int, dict | None, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    return code, json.loads(lines[-1]) if code == 0 and lines else None, err


def test_collect_files_runs_as_an_experiment_with_their_report(db, capsys):
    path, ids = db
    a = f"{ids['A', 0]},{ids['A', 1]}"
    b = f"{ids['B', 0]},{ids['B', 1]}"
    code, made, err = run_cli(capsys, "experiments", "collect", "by hand", "--variant", f"A={a}",
                              "--variant", f"B={b}", "--db", str(path))
    assert code == 0, err
    store = Store.open(path)
    try:
        report = experiment_report(store, made["experiment_id"])
    finally:
        store.close()
    table = {row["variant"]: row for row in report["table"]}
    assert table["A"]["final_success_mean"] == pytest.approx(0.9)  # (0.8 + 1.0) / 2
    assert table["B"]["final_success_mean"] == pytest.approx(0.3)
    assert table["A"]["reached_90"] == "1/2" and table["A"]["preset"] == "DAPG"
    curves = {g["variant"]: g["curves"] for g in report["groups"]}
    assert curves["A"]["success_rate_mean"] == pytest.approx([0.1, 0.5, 0.9])
    stems = [stem for stem, _ in report_figures(report)]
    assert stems == ["door-success", "door-return", "door-final"]

    # A run already filed, an unknown run, a bad --variant: refused by name, nothing filed.
    code, _, err = run_cli(capsys, "experiments", "collect", "again", "--variant", f"A={a}",
                           "--db", str(path))
    assert code == 2 and f"[{ids['A', 0]}, {ids['A', 1]}] already belong" in err
    code, _, err = run_cli(capsys, "experiments", "collect", "x", "--variant", "A=999",
                           "--db", str(path))
    assert code == 2 and "[999] do not exist" in err
    code, _, err = run_cli(capsys, "experiments", "collect", "x", "--variant", "A:1,2",
                           "--db", str(path))
    assert code == 2 and "'A:1,2'" in err
    store = Store.open(path)
    try:
        assert [e.name for e in store.experiments.list()] == ["by hand"]
    finally:
        store.close()


@pytest.mark.browser
def test_report_figures_as_svg_and_png_files(db, tmp_path, capsys):
    path, ids = db
    code, made, err = run_cli(capsys, "experiments", "collect", "figures", "--variant",
                              f"A={ids['A', 0]},{ids['A', 1]}", "--variant",
                              f"B={ids['B', 0]},{ids['B', 1]}", "--db", str(path))
    assert code == 0, err
    experiment = str(made["experiment_id"])
    svg = tmp_path / "svg"
    code, out, err = run_cli(capsys, "experiments", "report", experiment, "--format", "svg",
                             "-o", str(svg), "--db", str(path))
    assert code == 0, err
    assert out["files"] == ["door-success.svg", "door-return.svg", "door-final.svg"]
    manifest = json.loads((svg / "figures.json").read_text())
    # Outside the working folder: the file name alone (no absolute machine path).
    assert manifest["database"] == path.name and manifest["experiment"]["name"] == "figures"
    assert manifest["figures"][0]["title"] == "success rate (mean action) — door"
    root = ET.parse(svg / "door-final.svg").getroot()
    assert root.tag.endswith("svg")
    text = (svg / "door-final.svg").read_text()
    assert "final success (last evaluation)" in text and "n=2" in text  # the bars' labels
    png = tmp_path / "png"
    code, _, err = run_cli(capsys, "experiments", "report", experiment, "--format", "png",
                           "-o", str(png), "--db", str(path))
    assert code == 0, err
    assert (png / "door-success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Never into an existing folder.
    code, _, err = run_cli(capsys, "experiments", "report", experiment, "--format", "png",
                           "-o", str(png), "--db", str(path))
    assert code == 2 and "exists" in err


def test_scorecard_verdicts_come_from_the_stored_runs(tmp_path, capsys):
    """Fig. 5.6's row judged from runs filed under the experiment file's name: masking ahead
    of vanilla by more than the margin reproduces; the same runs with vanilla ahead do not;
    an experiment file never run is 'not run'; a bad scorecard file is refused by row."""
    name = json.loads((REPO / "experiments" / "fig-5.6-masking.json").read_text())["name"]

    def filed(db, finals: dict[str, list[float]]) -> None:
        store = Store.open(db)
        variants = {label: [recorded_run(store, seed, [0.0, value], name=f"{label}-{seed}")
                            for seed, value in enumerate(values)]
                    for label, values in finals.items()}
        store.experiments.collect(name, variants, "test")
        store.close()

    good = tmp_path / "good.sqlite"
    filed(good, {"DAPG (true reward)": [1.0, 0.95, 1.0], "AIRL vanilla": [0.5, 0.6, 0.7],
                 "AIRL + masking": [0.9, 0.8, 0.85]})
    page = tmp_path / "scorecard.md"
    code, out, err = run_cli(capsys, "experiments", "scorecard", "-o", str(page),
                             "--db", str(good))
    assert code == 0, err
    rows = {r["figure"]: r for r in out["rows"]}
    assert rows["fig. 5.6"]["verdict"] == "reproduces"
    first = rows["fig. 5.6"]["checks"][0]
    assert first["a_summary"] == {"n": 3, "median": 0.85, "min": 0.8, "max": 0.9}
    assert first["difference"] == pytest.approx(0.25)
    assert rows["fig. 5.3"]["verdict"] == "not run" and rows["fig. 5.2"]["verdict"] == \
        "measured elsewhere"
    text = page.read_text()
    assert f"from `{good.name}`" in text and "85% [80%–90%], n=3" in text

    bad = tmp_path / "bad.sqlite"
    filed(bad, {"DAPG (true reward)": [1.0], "AIRL vanilla": [0.9, 0.9],
                "AIRL + masking": [0.5, 0.6]})
    code, out, _ = run_cli(capsys, "experiments", "scorecard", "--db", str(bad))
    assert {r["figure"]: r["verdict"] for r in out["rows"]}["fig. 5.6"] == "does not reproduce"

    broken = tmp_path / "card.json"
    broken.write_text(json.dumps({"rows": [{"figure": "fig. 9", "claim": "x",
                                            "experiment": "fig-5.6-masking.json",
                                            "checks": [{"a": "A", "b": "B", "op": ">",
                                                        "metric": "speed"}]}]}))
    code, _, err = run_cli(capsys, "experiments", "scorecard", "--file", str(broken),
                           "--db", str(good))
    assert code == 2 and "rows[0].checks[0]: metric 'speed'" in err
