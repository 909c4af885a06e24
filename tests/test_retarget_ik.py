"""Finger IK: reachable targets are reached within limits; warm starts track motion."""

from __future__ import annotations

import numpy as np
import pytest

from backend.retarget.ik import IK_TARGETS, TIP_LANDMARKS, FingerIK, HandKinematics, IKConfig
from backend.sim.tasks import load


@pytest.fixture(scope="module")
def hand() -> HandKinematics:
    return HandKinematics(load("relocate"))


@pytest.mark.parametrize("seed", range(3))
def test_ik_reaches_reachable_fingertip_targets(hand, seed):
    rng = np.random.default_rng(seed)
    q_true = hand.lower + rng.uniform(0.1, 0.9, hand.model.nq) * (hand.upper - hand.lower)
    targets = hand.landmarks(q_true)[list(IK_TARGETS)]
    ik = FingerIK(hand)
    q = ik.solve(targets, iterations=40)
    errors = ik.target_errors(targets)
    tips = [IK_TARGETS.index(i) for i in TIP_LANDMARKS]
    assert errors[tips].max() < 1e-3, errors
    assert errors.max() < 4e-3, errors  # intermediate joints weigh less than the tips
    assert np.all(q >= hand.lower - 1e-9) and np.all(q <= hand.upper + 1e-9)


def test_ik_respects_joint_limits_for_unreachable_targets(hand):
    rest = hand.landmarks(np.zeros(hand.model.nq))[list(IK_TARGETS)]
    wrist = hand.rest[0]
    targets = wrist + 1.6 * (rest - wrist)  # fingers far longer than the hand's
    ik = FingerIK(hand)
    q = ik.solve(targets, iterations=20)
    assert np.all(q >= hand.lower - 1e-9) and np.all(q <= hand.upper + 1e-9)


def test_warm_started_single_iterations_track_a_moving_hand(hand):
    rng = np.random.default_rng(4)
    q = 0.5 * (hand.lower + hand.upper)
    ik = FingerIK(hand)
    ik.solve(hand.landmarks(q)[list(IK_TARGETS)], iterations=30)
    errors = []
    for _ in range(100):  # about 0.5 rad/s per joint at 100 Hz
        q = np.clip(q + rng.normal(0.0, 0.005, q.shape), hand.lower, hand.upper)
        targets = hand.landmarks(q)[list(IK_TARGETS)]
        ik.solve(targets)
        errors.append(ik.target_errors(targets).max())
    assert np.mean(errors) < 1e-3
    assert np.max(errors) < 3e-3


def test_bone_scale_changes_the_hand(hand):
    longer = HandKinematics(load("relocate"), {"ffmiddle": 1.2})
    assert longer.finger_lengths()["index"] > hand.finger_lengths()["index"]
    with pytest.raises(KeyError):
        HandKinematics(load("relocate"), {"no_such_bone": 1.1})


def test_the_direct_qp_is_mink_solve_ik_bit_for_bit(hand):
    """The default path builds mink's QP itself (for speed); every recorded figure was
    measured through mink.solve_ik, so the two must agree exactly, limits active or not."""
    rng = np.random.default_rng(7)
    direct, via_mink = FingerIK(hand), FingerIK(hand, direct=False)
    assert direct._direct and not via_mink._direct  # the default is the direct path
    q = 0.5 * (hand.lower + hand.upper)
    wrist = hand.rest[0]
    at_limits = 0
    for step in range(150):
        q = np.clip(q + rng.normal(0.0, 0.05, q.shape), hand.lower, hand.upper)
        targets = hand.landmarks(q)[list(IK_TARGETS)] + rng.normal(0.0, 0.004, (16, 3))
        if step % 30 >= 20:  # out of reach: the joint limits bind
            targets = wrist + 1.4 * (targets - wrist)
        iterations = 3 if step % 50 == 0 else None
        a = direct.solve(targets, iterations=iterations)
        b = via_mink.solve(targets, iterations=iterations)
        assert np.array_equal(a, b), (step, np.abs(a - b).max())
        at_limits += int(np.any(a <= hand.lower + 1e-9) or np.any(a >= hand.upper - 1e-9))
    assert at_limits > 10  # the comparison covered solutions on the limits


def test_the_direct_qp_path_needs_daqp(hand):
    with pytest.raises(ValueError, match="quadprog"):
        FingerIK(hand, IKConfig(solver="quadprog"), direct=True)
