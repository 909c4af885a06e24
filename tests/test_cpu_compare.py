"""benchmarks/cpu_compare.py: its arguments (a folder that is no checkout is refused by name)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.scripts import load_benchmark

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("cpu_compare")


@pytest.mark.parametrize(("argv", "named"), [
    (["--before", "no-such-checkout", "--after", str(REPO)], "--before no-such-checkout"),
    (["--before", str(REPO), "--after", str(REPO / "tests")], "--after"),
    (["--before", str(REPO), "--after", str(REPO), "--rounds", "0"], "--rounds"),
])
def test_bad_arguments_are_refused_by_name(bench, capsys, argv, named):
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert named in capsys.readouterr().err


def test_a_missing_policy_names_where_it_was_looked_for(bench, capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("DEXSTUDIO_SHARED", str(tmp_path))
    with pytest.raises(SystemExit):
        bench.main(["--before", str(REPO), "--after", str(REPO)])
    assert str(tmp_path / "data" / "dapg" / "policies" / "relocate-v0.pickle") in capsys.readouterr().err
