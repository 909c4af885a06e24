"""Task energies of the PSO grasp refinement: E_task per task, and when PSO is active.

`GraspPSO` (backend.retarget.pso) simulates each particle one control step from the session's
state and asks the task's energy object how good the result is (`task_energy`, lower is
better) and whether PSO should run at all (`active`: the task's proximity rule; an energy
with `min_closure_rad` > 0, door's, also needs the tracked hand that closed, which
`GraspPSO.active` checks on the step's joint targets). Which class
serves which task is `backend.retarget.task_registry`'s business; every energy here has the
same interface:

    energy.palm_site, energy.anchor(data)           the palm and what it grasps (point, world)
    energy.active(data) -> bool                     the proximity rule
    energy.finger_gaps(data, anchor) -> (5,)        finger–surface gaps, metres
    energy.snapshot(model, data) -> tuple           what a particle's result is compared with
    energy.task_energy(model, data, gaps, before)   E_task of one simulated particle

**relocate** (`GraspEnergy`, weights in `PSOConfig`): close a firm grasp on the ball that
moves with the palm — finger gaps, contacts, grip force, slip; active while ‖palm − ball‖ <
`PSOConfig.activation_distance` (0.075 m, the thesis's rule).

**door** (`DoorEnergy`, weights in `DoorEnergyConfig`): grip the lever handle, turn the latch,
pull the door open. Terms (after the particle's control step), each dimensionless:

    gap       w_gap 1.0       per finger, the gap between its nearest segment and the
                              handle bar's surface (a capsule: distance to its axis segment
                              minus its radius), plus pressing deeper than squeeze_depth_m,
                              per cm, weighted mean (thumb double, little finger half)
    contact   w_contact 1.0   −(0.4 thumb + 0.15 per finger + 0.1 palm touching the latch
                              and handle) / 1.1
    force     w_force 1.0     shortfall of the hand–handle normal force from grip_force_n
                              (8 N), as a fraction of it
    progress  w_progress 1.0  −(latch turned + door opened over the step) per 0.01 rad:
                              the grip that passes the demonstrated turn and pull on to the
                              door is better than one the handle slides out of
    slip      w_slip 0.1      the handle's velocity relative to the palm per 10 cm/s (×
                              readiness) plus the handle receding from the palm per 5 mm
    reach     w_reach 1.0     1 − readiness: a hand not yet at the handle holds nothing (the
                              same for every particle of a step, as the swarm moves the
                              fingers only: it ranks states, not particles)

    E_task = readiness · (w_gap·gap + w_contact·contact + w_force·force)
             + w_progress·progress + w_slip·slip + w_reach·reach

readiness fades the grasp terms in from 0 at palm–bar distance grasp_ramp_m[0] (0.06 m) to
1 at grasp_ramp_m[1] (0.03 m from the bar's axis, about where a demonstrator's palm sits on
the handle: 2.7 cm in the DAPG human door demos), so the fingers do not close on a handle the
palm has not reached. Proximity rule: PSO runs while the palm (grasp site) is within
activation_distance (0.07 m) of the handle bar's axis segment — nearer a lever than any
point of it — and the tracked hand is closed (the mean target of the four fingers' flexion
joints ≥ min_closure_rad, 0.35 rad; the handle posture's is 0.64): a demonstrator opens the
door by letting go half-way through the pull, and the grip terms would hold on.

**hammer** (`HammerEnergy`, weights in `HammerEnergyConfig`): a firm grasp of the handle that
holds against the strike. Terms (after the particle's control step), each dimensionless:

    gap       w_gap 1.0       per finger, the gap to the handle's surface (a capsule, as
                              door's bar) plus pressing deeper than squeeze_depth_m, per cm,
                              weighted mean (thumb double, little finger half)
    contact   w_contact 1.0   −(0.4 thumb + 0.15 per finger + 0.1 palm touching the hammer)
                              / 1.1
    force     w_force 1.0     shortfall of the hand–hammer normal force from grip_force_n
                              (12 N, relocate's), as a fraction of it
    progress  w_progress 1.0  −(nail driven over the step) per mm: the grip that passes the
                              strike on to the nail is better than one the hammer turns in
    slip      w_slip 0.25     the hammer's speed relative to the palm per 10 cm/s plus its
                              relative angular speed per rad/s, × readiness (the strike's
                              reaction turns a hammer held weakly)
    seat      w_seat 1.0      the palm–handle distance's change over the step per 5 mm: a
                              grasp that pulls the handle, lying on the table, up into the
                              palm holds at the lift; one the handle recedes from does not
    reach     w_reach 1.0     1 − readiness (the same for every particle of a step)

    E_task = readiness · (w_gap·gap + w_contact·contact + w_force·force)
             + w_progress·progress + w_slip·slip + w_seat·seat + w_reach·reach

readiness fades the grasp terms in from 0 at palm–handle-axis distance grasp_ramp_m[0]
(0.06 m) to 1 at grasp_ramp_m[1] (0.035 m: the DAPG hammer policy's grasp site arrives
3.4–4.2 cm from the axis and ends 5–10 mm from it once the handle is in the palm). Proximity
rule: PSO runs while the palm (grasp site) is within activation_distance (0.08 m) of the
handle's axis segment, so it holds on through the lift and the swings.

**pen** (`PenEnergy`, weights in `PenEnergyConfig`): keep the pen in the hand while rotating
it toward the goal orientation; its terms, weights and proximity rule are in
`backend/retarget/energies/pen.py`.

One module per task (relocate, door, hammer, pen) on a shared base (`base.HandEnergy`); this
package re-exports their classes.

Must not import torch, FastAPI or the store.
"""

from backend.retarget.energies.base import HandEnergy
from backend.retarget.energies.door import DoorEnergy, DoorEnergyConfig
from backend.retarget.energies.hammer import HammerEnergy, HammerEnergyConfig
from backend.retarget.energies.pen import PenEnergy, PenEnergyConfig
from backend.retarget.energies.relocate import GraspEnergy

__all__ = ["DoorEnergy", "DoorEnergyConfig", "GraspEnergy", "HammerEnergy",
           "HammerEnergyConfig", "HandEnergy", "PenEnergy", "PenEnergyConfig"]
