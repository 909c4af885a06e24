"""PSO grasp refinement: never worse than its seed, quiet pyswarms, symmetric velocities."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import numpy as np
import pytest

from backend.retarget.pso import GraspPSO, PSOConfig, make_optimizer
from backend.retarget.retargeter import OnlineRetargeter, RetargetConfig
from backend.retarget.synthetic import SyntheticConfig, SyntheticDemonstrator
from backend.sim.env import Simulation
from backend.sim.tasks import load
from tests.conftest import REPO


@pytest.fixture
def at_the_ball():
    """A retargeter whose hand has just closed on the ball (PSO off while getting there)."""
    task = load("relocate")
    demo = SyntheticDemonstrator(task, config=SyntheticConfig(noise_mm=0.0, latency_s=0.0),
                                 seed=0)
    state = task.sample_initial_state(np.random.default_rng(1000))
    sim = Simulation(task)
    sim.reset(state)
    rt = OnlineRetargeter(task, sim, config=RetargetConfig(pso_enabled=False))
    frames = demo.episode(state, steps=200, seed=0)
    probe = GraspPSO(task, sim, rt.control, PSOConfig(threads=1))
    index = 0
    for index, frame in enumerate(frames):
        action, _ = rt.step(frame)
        rt.control.apply(sim, action)
        palm = sim.data.site_xpos[probe.energy.palm_site]
        if np.linalg.norm(palm - sim.data.xpos[probe.energy.obj_body]) < 0.045 and index > 70:
            break
    probe.close()
    yield task, sim, rt, frames[index + 1:]
    rt.close()


@pytest.mark.parametrize("threads", [1, 2])
def test_pso_never_returns_a_worse_energy_than_its_seed(at_the_ball, threads):
    task, sim, rt, frames = at_the_ball
    pso = GraspPSO(task, sim, rt.control, PSOConfig(seed=3, threads=threads))
    assert pso.active(sim)
    for frame in frames[:4]:
        action, _ = rt.step(frame)
        previous = None if pso._previous is None else pso._previous.copy()
        result = pso.refine(sim, rt.q_target, action)
        assert result.energy <= result.seed_energy
        assert result.evaluations >= pso.config.n_particles
        assert 1 <= result.iterations <= pso.config.iterations
        # Re-simulating seed and result from the same state reproduces both energies.
        pso._previous = previous
        offsets = np.stack([np.zeros(len(pso.searched)),
                            result.offset[pso.searched] / pso.radius])
        again = pso.evaluate(sim, rt.q_target, action, offsets)
        assert again[0] == pytest.approx(result.seed_energy, abs=1e-9)
        assert again[1] == pytest.approx(result.energy, abs=1e-9)
        pso._previous = result.offset[pso.searched] / pso.radius
        rt.control.apply(sim, result.action)
    pso.close()


def test_pyswarms_is_quiet_and_its_initial_velocities_are_symmetric(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    config = PSOConfig(n_particles=64, velocity_clamp=0.3)
    opt = make_optimizer(22, config)
    opt.reset()
    assert not (tmp_path / "report.log").exists()
    assert root.handlers == handlers and root.level == level
    velocity = opt.swarm.velocity
    assert velocity.min() < 0 < velocity.max()
    assert np.abs(velocity).max() <= 0.3
    cost, _ = opt.optimize(lambda x: np.sum(x * x, axis=1), iters=3, verbose=False)
    assert np.isfinite(cost)
    assert not (tmp_path / "report.log").exists()


def test_a_process_that_ends_without_atexit_leaves_no_file_behind(tmp_path):
    # Worker processes end with os._exit (multiprocessing's children skip atexit): pyswarms'
    # quiet logging config must not be a temporary file each of them leaves in $TMPDIR.
    script = ("import os\n"
              "from backend.retarget.pso import PSOConfig, make_optimizer\n"
              "make_optimizer(4, PSOConfig(n_particles=8)).reset()\n"
              "os._exit(0)\n")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    subprocess.run([sys.executable, "-c", script], check=True, cwd=REPO, env=env, timeout=120)
    assert list(tmp.iterdir()) == []


def test_pso_config_validates():
    with pytest.raises(ValueError):
        PSOConfig(n_particles=1)
    with pytest.raises(ValueError):
        PSOConfig(iterations=0)
    # The thesis's constriction-factor c1 2.8 / c2 1.3 in inertia form.
    phi = 2.8 + 1.3
    chi = 2.0 / abs(2.0 - phi - np.sqrt(phi * phi - 4.0 * phi))
    config = PSOConfig()
    assert config.w == pytest.approx(chi, abs=1e-4)
    assert config.c1 == pytest.approx(chi * 2.8, abs=1e-3)
    assert config.c2 == pytest.approx(chi * 1.3, abs=1e-3)


def test_threaded_particle_evaluation_matches_one_thread(at_the_ball):
    # The particle threads share the energy object; any shared scratch buffer in it is a data
    # race (a contact-force buffer was one: PSO results then differed between same-seed runs).
    task, sim, rt, frames = at_the_ball
    one = GraspPSO(task, sim, rt.control, PSOConfig(threads=1))
    two = GraspPSO(task, sim, rt.control, PSOConfig(threads=2))
    offsets = np.random.default_rng(5).uniform(-1.0, 1.0, (64, len(one.searched)))
    try:
        for frame in frames[:6]:
            action, _ = rt.step(frame)
            expected = one.evaluate(sim, rt.q_target, action, offsets)
            for _ in range(5):
                np.testing.assert_array_equal(two.evaluate(sim, rt.q_target, action, offsets),
                                              expected)
            rt.control.apply(sim, action)
    finally:
        one.close()
        two.close()


def test_particle_evaluation_equals_simulating_a_full_copy(at_the_ball):
    # Particles restore the session's state with mj_setState instead of copying the whole
    # mjData; each energy must equal stepping an exact copy of the session's simulation.
    task, sim, rt, frames = at_the_ball
    pso = GraspPSO(task, sim, rt.control, PSOConfig(threads=2))
    fork = Simulation(task)
    rt.control.configure(fork)
    offsets = np.random.default_rng(9).uniform(-1.0, 1.0, (8, len(pso.searched)))
    try:
        for frame in frames[:3]:
            action, _ = rt.step(frame)
            energies = pso.evaluate(sim, rt.q_target, action, offsets)
            before = pso.energy.snapshot(sim.model, sim.data)
            for offset, energy in zip(offsets, energies, strict=True):
                fork.copy_from(sim)
                rt.control.apply(fork, pso.actions_for(action, offset[None])[0])
                obj = fork.data.xpos[pso.energy.obj_body]
                expected = (pso.pose_energy(offset[None])[0] + pso.config.w_task
                            * pso.energy.task_energy(fork.model, fork.data,
                                                     pso.energy.finger_gaps(fork.data, obj),
                                                     before))
                assert energy == pytest.approx(expected, rel=1e-12, abs=1e-12)
            assert np.ptp(energies) > 0  # the particles really differ
            rt.control.apply(sim, action)
    finally:
        pso.close()


def test_concurrent_pso_sessions_get_exactly_the_results_they_get_alone(at_the_ball):
    """pyswarms draws from numpy's process-global generator: two studio sessions refining at
    once in their own threads must not perturb each other's swarms."""
    import threading

    task, sim, rt, frames = at_the_ball
    action, _ = rt.step(frames[0])
    q_target = rt.q_target.copy()
    state = sim.get_state()

    def refinements(seed: int, out: list, barrier: threading.Barrier | None = None) -> None:
        own = Simulation(task)
        own.reset(state)
        pso = GraspPSO(task, own, rt.control, PSOConfig(seed=seed, threads=1))
        try:
            if barrier is not None:
                barrier.wait()
            for _ in range(8):
                result = pso.refine(own, q_target, action)
                out.append((result.energy, result.action.copy()))
        finally:
            pso.close()

    alone = {}
    for seed in (3, 4):
        alone[seed] = []
        refinements(seed, alone[seed])
    together = {3: [], 4: []}
    barrier = threading.Barrier(2)
    threads = [threading.Thread(target=refinements, args=(seed, together[seed], barrier))
               for seed in (3, 4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    for seed in (3, 4):
        assert len(together[seed]) == 8
        for (e_alone, a_alone), (e_both, a_both) in zip(alone[seed], together[seed], strict=True):
            assert e_both == e_alone
            np.testing.assert_array_equal(a_both, a_alone)


def test_pipelined_refinement_is_the_same_swarm_applied_k_steps_later(at_the_ball):
    """pipeline_lag_steps 2: step t's refinement, run on a frozen copy of the simulation in
    the background, is exactly the synchronous refinement of step t's state (same seed) and
    reaches the action of step t + 2 — offline, whatever the machine's speed. In real time
    it is taken as soon as it has finished."""
    task, sim, rt, frames = at_the_ball
    # A step at which the swarm moves the fingers (it keeps the IK targets on some).
    for index in range(40):
        action, _ = rt.step(frames[index])
        sync = GraspPSO(task, sim, rt.control, PSOConfig(seed=5, threads=1))
        expected = sync.refine(sim, rt.q_target, action)
        sync.close()
        if np.any(expected.offset != 0):
            break
        rt.control.apply(sim, action)
    assert np.any(expected.offset != 0) and expected.energy < expected.seed_energy
    piped = GraspPSO(task, sim, rt.control, PSOConfig(seed=5, threads=1, pipeline_lag_steps=2))
    try:
        assert piped.pipelined
        assert piped.pipeline_step(sim, rt.q_target, action, realtime=False) is None
        for frame in frames[index + 1:index + 2]:
            rt.control.apply(sim, action)  # the session's simulation goes on meanwhile
            action, _ = rt.step(frame)
            assert piped.pipeline_step(sim, rt.q_target, action, realtime=False) is None
        rt.control.apply(sim, action)
        action, _ = rt.step(frames[index + 2])
        applied = piped.pipeline_step(sim, rt.q_target, action, realtime=False)
        np.testing.assert_array_equal(applied.offset, expected.offset)
        assert (applied.energy, applied.seed_energy) == (expected.energy, expected.seed_energy)
        # The offsets ride on this step's own action (its IK targets moved on since).
        searched = piped.searched
        np.testing.assert_allclose(applied.action, piped.actions_for(
            action, (expected.offset[searched] / piped.radius)[None])[0])
        assert not np.allclose(applied.action, expected.action)
        # Real time: the refinement started at this step is taken once done, one step on.
        first = piped._latest
        piped._job.result()
        rt.control.apply(sim, applied.action)
        action, _ = rt.step(frames[index + 3])
        assert piped.pipeline_step(sim, rt.q_target, action, realtime=True) is not None
        assert piped._latest is not first and piped._job_step == piped._step
        piped.idle()  # PSO off: nothing in flight, nothing applied any more
        assert piped._job is None and piped._latest is None
    finally:
        piped.close()
