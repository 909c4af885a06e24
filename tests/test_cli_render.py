"""`dexstudio render demo` and `dexstudio render policy` through the CLI's entry point
(`backend.cli.main`, in-process): the video exists, OpenCV reads it back with the frame count
the command reports, frames are drawn; bad ids, files, cameras and extensions are refused by
name with exit status 2, and an existing output file survives a failed render."""

from __future__ import annotations

import json
import math

import cv2
import pytest

from backend.cli import main
from backend.core.config import Settings
from backend.store import Store
from backend.store.transfer import import_demos
from tests.conftest import DOOR_DEMOS, POLICIES, require_shared


def read_frames(path) -> list:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (frame := capture.read())[0]:
        frames.append(frame[1])
    return frames


def run(capsys, *argv: str) -> tuple[int, dict | None, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    return code, (json.loads(lines[-1]) if code == 0 else None), err


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    """The DAPG door demos (no joint positions: replayed when drawn) and a finished BC run."""
    from tests.helpers.runs import finished_bc_run

    path = tmp_path_factory.mktemp("render") / "render.sqlite"
    store = Store.open(path)
    import_demos(store, require_shared(DOOR_DEMOS).read_bytes(), "dapg", "door")
    finished_bc_run(store, Settings(db=path, workers=0), demos="ids:1,2")
    store.close()
    return str(path)


def test_render_demo(db, tmp_path, capsys):
    out = tmp_path / "demo.webm"
    code, info, _ = run(capsys, "render", "demo", "3", "--out", str(out), "--size", "64x48",
                        "--fps", "25", "--camera", "fixed", "--db", db)
    assert code == 0
    length = Store.open(db).demos.get(3).length
    frames = read_frames(out)
    assert len(frames) == info["frames"] == math.ceil(length / 4)
    assert (info["source"], info["camera"], info["fps"]) == ("replayed", "fixed", 25.0)
    assert frames[0].shape == (48, 64, 3) and frames[len(frames) // 2].std() > 10


def test_render_policy_file_and_run(db, tmp_path, capsys):
    out = tmp_path / "expert.avi"
    code, info, _ = run(capsys, "render", "policy", str(require_shared(POLICIES / "door-v0.pickle")),
                        "--task", "door", "--episodes", "2", "--out", str(out), "--size", "48x32",
                        "--fps", "20", "--db", db)
    assert code == 0
    assert info["episodes"] == 2 and len(info["successes"]) == 2
    assert info["sources"] == ["policy rollout"] * 2  # not "recorded": no demo was drawn
    assert len(read_frames(out)) == info["frames"] == 2 * math.ceil(200 / 5)
    assert read_frames(out)[30].std() > 10

    out = tmp_path / "run.webm"
    code, info, _ = run(capsys, "render", "policy", "1", "--episodes", "1", "--out", str(out),
                        "--size", "48x32", "--fps", "20", "--db", db)
    assert code == 0 and info["run_id"] == 1 and info["task"] == "door"
    assert len(read_frames(out)) == info["frames"] == 40


@pytest.mark.parametrize(("argv", "message"), [
    (["demo", "99"], "demo 99 does not exist"),
    (["demo", "1", "--camera", "overhead"], "'overhead'"),
    (["demo", "1", "--size", "64by48"], "'64by48'"),
    (["policy", "77", "--episodes", "1"], "'77' is neither a policy file nor a run"),
    (["policy", "no-such.pt", "--task", "door"], "'no-such.pt': no such file"),
    (["policy", "1", "--task", "relocate"], "--task relocate does not match run 1's task door"),
])
def test_bad_values_are_named_and_keep_the_output(db, tmp_path, capsys, argv, message):
    out = tmp_path / "keep.webm"
    out.write_bytes(b"an earlier video")
    code, _, err = run(capsys, "render", *argv, "--out", str(out), "--db", db)
    assert code == 2 and message in err
    assert out.read_bytes() == b"an earlier video"


def test_unknown_extension_is_refused_before_rendering(db, tmp_path, capsys):
    code, _, err = run(capsys, "render", "demo", "1", "--out", str(tmp_path / "demo.gif"),
                       "--db", db)
    assert code == 2 and "'.gif'" in err and not (tmp_path / "demo.gif").exists()
