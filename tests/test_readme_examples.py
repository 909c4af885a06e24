"""The documented examples, run as written: the guide's "Download demos and policies" examples
against a real server (docs/guide/data.md), the README's researcher quickstart, and the
researchers' guide's client example (docs/guide/researchers.md).

The curl lines of the section's `sh` blocks run in bash, in order, in one folder, with `$DEX`,
`$TOKEN` and `$RUN` pointing at a `dexstudio serve` on 127.0.0.1 (door demos, relocate demos
from the DAPG policy, one finished tiny BC run on relocate). Each must return 2xx; every file
it writes must load (demos with our readers and plain numpy, policies with plain torch). The
section's `python` blocks then run in a fresh interpreter in that folder and must not import
DexStudio (the ONNX one not even torch).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import zipfile

import numpy as np
import onnxruntime
import pytest
import torch

from tests.conftest import DOOR_DEMOS, POLICIES, require_shared
from tests.helpers.server import REPO, Server, dexstudio, make_token, wait_for

SECTION = "## Download demos and policies"
NO_DEXSTUDIO = ("\nimport sys as _sys\n"
                "_ours = sorted(m for m in _sys.modules if m.split('.')[0] in ('backend', 'workers'))\n"
                "assert not _ours, f'imported DexStudio modules: {_ours}'\n")


def section() -> str:
    text = (REPO / "docs" / "guide" / "data.md").read_text(encoding="utf-8")
    start = text.index(SECTION)
    end = text.find("\n## ", start + len(SECTION))
    return text[start:end if end > 0 else None]


def blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", section(), flags=re.S)


def curl_lines() -> list[str]:
    lines = []
    for block in blocks("sh"):
        for line in block.replace("\\\n", " ").splitlines():
            if line.strip().startswith("curl "):
                lines.append(line.strip())
    return lines


def stop_server(server: Server) -> None:
    """Stop `serve` by its PID, then what is left of its process group: its local workers
    (uvicorn re-raises SIGTERM after its shutdown, so `serve` can exit before stopping them)."""
    server.stop()
    with contextlib.suppress(ProcessLookupError):  # no process of the group is left
        os.killpg(server.proc.pid, signal.SIGTERM)


def test_section_covers_every_download():
    commands = "\n".join(curl_lines())
    for needle in ("/api/demos?", "/api/demos/1\"", "format=dapg", "format=npz", "format=json",
                   "/api/demos/export?", "/api/demos/import", "/api/policies?",
                   "format=torchscript", "format=state_dict", "format=onnx",
                   "format=torch_export", "format=minari"):
        assert needle in commands, needle
    code = "\n".join(blocks("python"))
    assert "torch.jit.load" in code and "torch.zeros(1, 39)" in code and "weights_only=True" in code
    assert "ort.InferenceSession" in code and "torch.export.load" in code
    assert "minari.load_dataset" in code


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    db = tmp_path_factory.mktemp("readme") / "readme.sqlite"
    dexstudio("demos", "import", str(require_shared(DOOR_DEMOS)), "--task", "door", db=db)
    dexstudio("demos", "generate", "--task", "relocate", "--episodes", "2", "--envs", "2",
              "--policy", str(require_shared(POLICIES / "relocate-v0.pickle")), db=db)
    token = make_token(db, role="researcher", name="readme")
    srv = Server(db, workers=1).wait_ready()
    try:
        with srv.client(token) as client:
            response = client.post("/api/runs", json={"preset": "BC", "task": "relocate",
                                                      "config": {"epochs": 1, "eval_episodes": 1}})
            assert response.status_code == 201, response.text
            run_id = response.json()["runs"][0]["id"]
            status = wait_for(lambda: (s := client.get(f"/api/runs/{run_id}").json()["status"])
                              in ("succeeded", "failed", "cancelled") and s, timeout=180,
                              what="the BC run")
            assert status == "succeeded"
        srv.env = {"DEX": srv.url, "TOKEN": token, "RUN": str(run_id)}
        yield srv
    finally:
        stop_server(srv)


def check_file(path) -> None:
    from backend.store.formats import read_demos

    data = path.read_bytes()
    name = path.name
    if name.endswith(".ts.pt"):
        module = torch.jit.load(str(path))
        assert module(torch.zeros(1, 39)).shape == (1, 30)
    elif name.endswith(".onnx"):
        session = onnxruntime.InferenceSession(data, providers=["CPUExecutionProvider"])
        assert session.run(None, {"observation": np.zeros((2, 39), np.float32)})[0].shape == (2, 30)
    elif name.endswith(".pt2"):
        assert torch.export.load(str(path)).module()(torch.zeros(2, 39)).shape == (2, 30)
    elif name.endswith(".pt"):
        policy = torch.load(io.BytesIO(data), weights_only=True)
        assert policy["architecture"]["obs_dim"] == 39 and policy["task"] == "relocate"
    elif name.endswith(".npz"):
        archive = np.load(io.BytesIO(data), allow_pickle=False)
        assert "meta" in archive.files and archive["demo0/observations"].shape[1] == 39
        assert read_demos(data, "npz", "door")
    elif name.endswith(".pickle"):
        assert read_demos(data, "dapg", "door")
    elif name.endswith(".zip"):  # a Minari dataset folder, zipped
        import minari

        with zipfile.ZipFile(path) as archive:
            archive.extractall(path.parent / "check-minari")
        [metadata] = (path.parent / "check-minari").glob("**/data/metadata.json")
        assert minari.MinariDataset(metadata.parent).total_episodes == 3
    elif name.endswith(".json"):
        assert json.loads(data)["format"] == "dexstudio-demos" and read_demos(data, "json", "door")
    else:
        raise AssertionError(f"unexpected download {name}")


@pytest.mark.server
def test_readme_curl_and_python_examples_work(server, tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), **server.env}
    lines = curl_lines()
    assert len(lines) >= 11
    for line in lines:
        # -w adds the status code as a last line; the command is otherwise run as written.
        proc = subprocess.run(["bash", "-c", line + " -w '\\n%{http_code}'"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, f"{line}\n{proc.stderr}"
        *body, status = proc.stdout.rstrip("\n").split("\n")
        assert status in ("200", "201"), f"{line}: HTTP {status}"
        output = re.search(r"-o (\S+)", line)
        if output:
            check_file(tmp_path / output.group(1))
        else:
            assert json.loads("\n".join(body)) is not None, line
    with server.client(server.env["TOKEN"]) as client:
        imported = client.get("/api/demos", params={"tag": "reimported"}).json()
    assert imported["total"] == 3 and {d["demonstrator"] for d in imported["demos"]} == {"alice"}

    outputs = []
    for code in blocks("python"):
        if "onnxruntime" in code:  # the ONNX policy needs no torch either
            code += "\nimport sys as _sys\nassert 'torch' not in _sys.modules, 'imported torch'\n"
        proc = subprocess.run([sys.executable, "-I", "-c", code + NO_DEXSTUDIO], cwd=tmp_path,
                              capture_output=True, text=True, timeout=120,
                              env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
        assert proc.returncode == 0, f"{code}\n{proc.stderr}"
        outputs.append(proc.stdout)
    npz, minari_dataset, onnx, exported, script, state_dict = outputs
    assert npz.split()[0] == "3"
    assert minari_dataset.split() == ["3", "AdroitHandDoor-v1", "28", "bool"]
    assert onnx.split("\n")[:2] == ["relocate", "(1, 30)"]  # ONNX in onnxruntime, no torch
    assert "torch.Size([4, 30])" in exported and "torch.Size([1, 30])" in script
    assert "relocate torch.Size([1, 30])" in state_dict


# ====================================================================== quickstart
QUICKSTART = "## Quickstart: researchers"


def quickstart_commands() -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    start = text.index(QUICKSTART)
    end = text.find("\n## ", start + len(QUICKSTART))
    [block] = re.findall(r"```sh\n(.*?)```", text[start:end], flags=re.S)
    return [line.split("  #")[0].strip() for line in block.splitlines()
            if line.strip().startswith("dexstudio ")]


@pytest.mark.server
def test_the_researcher_quickstart_works_with_only_the_repository(tmp_path):
    """The quickstart's commands, as written, in a folder holding nothing but the repository's
    `assets/` (no ../shared data): demos through the retargeter, a recording retargeted, BC
    trained and its policy evaluated."""
    commands = quickstart_commands()
    assert [c.split()[1] for c in commands] == ["demonstrate", "retarget", "demos", "train",
                                                 "eval", "demos"]
    (tmp_path / "assets").symlink_to(REPO / "assets")
    env = {**os.environ, "DEXSTUDIO_DB": str(tmp_path / "db" / "dexstudio.sqlite"),
           "PATH": f"{os.path.dirname(sys.executable)}:{os.environ.get('PATH', '')}",
           "DEXSTUDIO_SHARED": "/nonexistent"}
    outputs = []
    for command in commands:
        proc = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{command}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        outputs.append(proc.stdout)
    demonstrate, retarget = (json.loads(o.strip().splitlines()[-1]) for o in outputs[:2])
    assert demonstrate["episodes"] == 3 and len(demonstrate["ids"]) == 3
    assert retarget["steps"] == 200
    assert outputs[2].count("relocate") >= 4  # demos list: the 3 synthetic demos and the retarget
    assert (tmp_path / "runs" / "bc-relocate" / "policy.pt").is_file()
    evaluation = json.loads(outputs[4].strip().splitlines()[-1])
    assert 0.0 <= evaluation["success_rate"] <= 1.0 and evaluation["episodes"] == 10
    exported = json.loads(outputs[5].strip().splitlines()[-1])
    assert exported["format"] == "lerobot" and exported["episodes"] == 4
    assert (tmp_path / "runs" / "relocate-lerobot" / "meta" / "info.json").is_file()


# ====================================================================== client example
@pytest.mark.server
def test_readme_client_example_records_a_run(server, tmp_path):
    """The "Runs from your own training script" example, as written but for the server's
    address and a real token, in a fresh interpreter."""
    text = (REPO / "docs" / "guide" / "researchers.md").read_text(encoding="utf-8")
    start = text.index("### Runs from your own training script")
    [code] = re.findall(r"```python\n(.*?)```", text[start:text.index("\n## ", start)], flags=re.S)
    assert 'token="…"' in code and "http://127.0.0.1:8000" in code
    code = code.replace("http://127.0.0.1:8000", server.url).replace(
        'token="…"', f'token="{server.env["TOKEN"]}"')
    proc = subprocess.run([sys.executable, "-c", code + "\nprint(run.id)"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    run_id = int(proc.stdout.split()[-1])
    with server.client(server.env["TOKEN"]) as client:
        record = client.get(f"/api/runs/{run_id}").json()
        metrics = client.get(f"/api/runs/{run_id}/metrics").json()["metrics"]
        policy = client.get(f"/api/runs/{run_id}/policy")
    assert (record["status"], record["tags"], record["name"]) == ("succeeded", ["baseline"],
                                                                  "my script")
    assert [m["success_rate"] for m in metrics] == pytest.approx([0.1, 0.2, 0.3])
    assert policy.status_code == 200
