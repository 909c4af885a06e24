"""Ray scale-out: the Ray sampler equals the serial one; a run executes on a local Ray head
(started on 127.0.0.1 by the test and stopped by its PID) with SQLite as the record."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
import time

import numpy as np
import pytest

from backend.sim.sampler import SerialSampler
from backend.sim.tasks import load
from backend.store import RunSpec, Store
from tests.conftest import DOOR_DEMOS, require_shared
from tests.helpers.server import REPO, WorkerProcess, dexstudio, free_port, wait_for
from tests.test_sampler import LinearPolicy

RAY_ENV = {"RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0"}
# Ray reads its auth mode into a cached config when it is imported, so the mode is set here,
# before the import: an inherited RAY_AUTH_MODE=token would otherwise leave this process in
# token mode while the clusters these tests start (with RAY_ENV) run without tokens, and the
# driver's first RPC to its own head fails with AuthenticationError. (It applies to the whole
# pytest session; nothing else in it uses Ray.)
os.environ.update(RAY_ENV)
ray = pytest.importorskip("ray")
pytestmark = pytest.mark.ray


@pytest.fixture
def ray_head():
    """`ray start --head --block` as our own child process on 127.0.0.1."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths are long
    port = free_port()
    env = {**os.environ, **RAY_ENV}
    proc = subprocess.Popen(
        [str(REPO / ".venv" / "bin" / "ray") if (REPO / ".venv" / "bin" / "ray").exists() else "ray",
         "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(port),
         "--num-cpus", "2", "--temp-dir", temp, "--include-dashboard", "false",
         "--disable-usage-stats"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        yield address
    finally:
        # `ray start --block` answers SIGTERM by stopping its node, but took the whole 30 s it
        # was given (every test session paid it): after a few seconds the group is killed.
        os.killpg(proc.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5)
        with contextlib.suppress(ProcessLookupError):  # the rest of the node's processes
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        time.sleep(1)
        shutil.rmtree(temp, ignore_errors=True)


def test_ray_sampler_matches_serial():
    from backend.sim.ray_sampler import RaySampler

    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    ray.init(address="local", num_cpus=2, include_dashboard=False, _temp_dir=temp,
             log_to_driver=False)
    try:
        task = load("relocate", horizon=20)
        policy = LinearPolicy(task.obs_dim, task.act_dim)
        sampler = RaySampler(task, n_actors=2, envs_per_actor=2)
        remote = sampler.sample(policy, 5, seed=11)
        sampler.close()
        local = SerialSampler(task).sample(policy, 5, seed=11)
        for a, b in zip(local, remote, strict=True):
            np.testing.assert_array_equal(a.observations, b.observations)
            np.testing.assert_array_equal(a.actions, b.actions)
            np.testing.assert_array_equal(a.rewards, b.rewards)
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def test_run_on_a_ray_cluster(ray_head, tmp_path):
    db = tmp_path / "ray.sqlite"
    dexstudio("demos", "import", str(require_shared(DOOR_DEMOS)), "--task", "door", db=db)
    store = Store.open(db)
    (run_id,) = store.runs.create_many([RunSpec(
        algo="dapg", task="door", seed=0, demo_ids=list(range(1, 26)), iterations=2,
        group_id="ray", backend="ray", task_overrides={"horizon": 30},
        config={"iterations": 2, "trajectories": 4, "eval_episodes": 1, "checkpoint_every": 1})])
    worker = WorkerProcess(db, "--backend", "ray", "--ray-address", ray_head, extra_env=RAY_ENV)
    try:
        wait_for(lambda: store.runs.get(run_id).status in ("succeeded", "failed"), timeout=240,
                 interval=1, what="the Ray run")
        record = store.runs.get(run_id)
        assert record.status == "succeeded", (record.error, worker.log_path.read_text()[-2000:])
        assert [m["iteration"] for m in store.runs.metrics(run_id)] == [1, 2]
        data, meta, iteration = store.runs.get_artifact(run_id, "policy_final")
        assert iteration == 2 and meta["obs_dim"] == 39 and len(data) > 1000
        assert any("executing on Ray" in line["message"] for line in store.runs.logs(run_id))
        assert worker.terminate() == 0
    finally:
        worker.stop()
