"""The scripted expert's phase table and its settings (:class:`ExpertConfig`: timing and
geometry). ``envs.expert`` plays them; every name here is also importable from there.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import scene

__all__ = ["PHASE_NAMES", "PANDA_MAX_JOINT_SPEED", "ExpertConfig"]

PHASE_NAMES = (
    "approach",
    "descend",
    "grasp",
    "lift",
    "shake",
    "place",
    "unclasp",
    "rise",
    "carry",
    "lower",
    "release",
    "retreat",
    "done",
)
_P = {name: i for i, name in enumerate(PHASE_NAMES)}
APPROACH, DESCEND, GRASP, LIFT, SHAKE = (_P[n] for n in PHASE_NAMES[:5])
PLACE, UNCLASP, RISE, CARRY, LOWER = (_P[n] for n in PHASE_NAMES[5:10])
RELEASE, RETREAT, DONE = (_P[n] for n in PHASE_NAMES[10:])
#: Phases in which the gripper is closed (holding an object).
_CLOSED = (GRASP, LIFT, SHAKE, PLACE, CARRY, LOWER)
#: Phases in which the held object must follow the hand (checked to diagnose drops).
_HOLDING = (LIFT, SHAKE, PLACE, CARRY, LOWER)

#: Panda maximum joint speeds (rad/s), from the Franka Emika Panda datasheet.
PANDA_MAX_JOINT_SPEED = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Timing and geometry of the scripted expert (seconds, metres, radians)."""

    approach_s: float = 1.8
    """Move from the current pose to above the object."""
    descend_s: float = 1.0
    """Descend to the grasp height."""
    grasp_s: float = 0.3
    """Close the fingers while holding still; the lift follows as soon as the finger command has
    ramped shut (0.04 m at ``finger_speed_m_s``: 0.27 s). Fingers stopped on the cube while the
    command squeezes on are a wait the observation does not show, so it is kept to a few steps
    (a 0.6 s grasp left 19 motionless steps before the lift)."""
    lift_s: float = 1.6
    """Lift the object."""
    shake_s: float = 1.6
    """Exploratory: shake the lifted object and listen."""
    place_s: float = 1.4
    """Exploratory: put a silent object back down where it was taken."""
    unclasp_s: float = 0.4
    """Exploratory: open the fingers on the table."""
    rise_s: float = 0.6
    """Exploratory: move up from the put-back object."""
    carry_s: float = 3.6
    """Carry the object to above the target box."""
    lower_s: float = 0.1
    """Settle above the box opening (moves only if ``release_z_m`` differs from ``lift_z_m``)."""
    release_s: float = 0.5
    """Open the fingers above the box floor."""
    lift_lead_s: float = 0.3
    """The lift hands over to the carry this long before its interpolation ends, with no
    settling hold: the carry starts while the lift still rises its last millimetre. A policy
    that sees only the present cannot time a wait; the lift's slow minimum-jerk tail and hold
    left the arm motionless 12-15 control steps at the top of the lift, where the two boxes'
    carries part."""
    carry_lead_s: float = 0.0
    """The carry has no settling hold and hands over (to ``lower``, then the release) this long
    before its interpolation ends. With its tail and hold the expert stood still 22 steps above
    the box before the fingers opened, longer than ACT's chunk of 20: trained policies held the
    cube there until the time limit. At 0 the fingers open as the arm arrives, after at most 13
    motionless steps, so a policy at rest above the box still finds the opening inside its
    chunk; a lead (the fingers opening while the arm still moves) leaves no such resting state
    in the demonstrations, and a policy that comes to rest short of the box does not open."""
    retreat_s: float = 1.0
    """Move up and away from the box."""
    move_fraction: float = 0.8
    """Fraction of each moving phase spent interpolating; the rest holds the goal (settling)."""
    max_hold_s: float = 0.3
    """The settling hold at the end of a moving phase lasts at most this long. A policy that sees
    only the present cannot tell how long the arm has stood still: a long hold before a change
    (the release above the box) is a wait it can never end, so holds are kept shorter than an
    action chunk."""
    hover_m: float = 0.12
    """Height of the approach pose above the object centre."""
    grasp_offset_m: float = 0.0
    """Grasp height of the fingertip centre above the object centre."""
    lift_z_m: float = scene.TABLE_Z_M + scene.BOX_WALL_HEIGHT_M + 0.05
    """Fingertip height while lifting, shaking and carrying: the held cube's bottom about 3 cm
    above the box walls (low and slow lifts keep the object from slipping in the fingers)."""
    release_z_m: float = scene.TABLE_Z_M + scene.BOX_WALL_HEIGHT_M + 0.05
    """Fingertip height at release (as carried: the cube drops about 3 cm into the box)."""
    place_clearance_m: float = 0.003
    """Put-back: how far above its resting height the object is let go."""
    shake_amplitude_m: float = 0.015
    """Shake: lateral (world y) amplitude."""
    shake_hz: float = 1.25
    """Shake frequency."""
    speed_fraction: float = 0.5
    """Joint targets move by at most this fraction of the Panda's maximum speed."""
    finger_speed_m_s: float = 0.15
    """Finger targets move at most this fast."""
    finger_open_m: float = scene.FINGER_MAX_M
    """Finger target when open (each finger; 0.04 m = 8 cm between the pads)."""
    finger_closed_m: float = 0.0
    """Finger target when closed (squeezes the 4 cm cube)."""
    ik_iters: int = 4
    """Damped least-squares iterations per control step (warm-started)."""
    ik_damping: float = 0.05
    """IK damping lambda (m)."""
    ik_rest_gain: float = 0.05
    """IK null-space pull towards the home posture per iteration."""
    hold_tolerance_m: float = 0.04
    """Diagnosis: an object farther than this from the fingertip centre while held was dropped."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("lift_lead_s", "carry_lead_s"):
                phase_s = self.lift_s if f.name == "lift_lead_s" else self.carry_s
                if not (np.isfinite(v) and 0 <= v < phase_s):
                    raise ValueError(
                        f"{f.name} must be in [0, {phase_s}) s (its phase's duration), got {v}"
                    )
            elif f.name.endswith("_s") and not (np.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be a positive duration in s, got {v}")
        if not 0 < self.move_fraction <= 1:
            raise ValueError(f"move_fraction must be in (0, 1], got {self.move_fraction}")
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction must be in (0, 1], got {self.speed_fraction}")
        if not 0 <= self.finger_closed_m < self.finger_open_m <= scene.FINGER_MAX_M:
            raise ValueError(
                f"need 0 <= finger_closed_m < finger_open_m <= {scene.FINGER_MAX_M}, got "
                f"{self.finger_closed_m}, {self.finger_open_m}"
            )
        if int(self.ik_iters) < 1:
            raise ValueError(f"ik_iters must be >= 1, got {self.ik_iters}")

    def durations_s(self) -> tuple[float, ...]:
        """Per-phase durations in ``PHASE_NAMES`` order (``done`` lasts forever)."""
        return (
            self.approach_s,
            self.descend_s,
            self.grasp_s,
            self.lift_s,
            self.shake_s,
            self.place_s,
            self.unclasp_s,
            self.rise_s,
            self.carry_s,
            self.lower_s,
            self.release_s,
            self.retreat_s,
            1e9,
        )
