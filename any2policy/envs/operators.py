"""Scripted operators of the suite where Meta-World's own are hard to imitate.

Meta-World's push expert (``SawyerPushV3Policy``) hovers 20 cm above the puck until the hand is within
2 cm of it in xy, then drops straight down: its action flips from "up to 20 cm" to "down" across a 2 cm
line. A demonstration crosses that line once, but a policy imitating it lands a few centimetres off,
low, where the expert's own answer is "all the way back up": the labels around the states a learner
visits contradict the demos (docs/notebook.md, 2026-12-18, ac99628: the demo model's push actions point
away from the expert's by step 4, cosine -0.1 to -0.7, in 18 of 18 test episodes).

:func:`funnel_push` approaches the same grasp along a funnel instead: the hand's target height above the
puck shrinks with its xy distance, so the action is a continuous function of the state everywhere
except at the grasp. Grasp and carry are Meta-World's (same offsets, grip effort and switch), except
that the gripper closes by the hand's distance to the grasp point, 5 mm from the puck centre Meta-World
measures to (with Meta-World's test: 23 instead of 24 of 24 expert push episodes, seeds 300+). Same
success test; on 24 scenes it succeeds 24/24 (stock 22/24), in 15 control steps on average (stock 26).
"""

from __future__ import annotations

import numpy as np

PUCK_OFFSET = np.array([-0.005, 0.0, 0.0])  # Meta-World's grasp point on the puck
GRASP_XY = 0.02  # hand within this of the grasp point in xy (m): Meta-World's switch to "descend"
GRASP_Z = 0.04  # ... and within this in height: carry the puck to the goal
GRIP_Z = 0.10  # height within which the gripper closes
LOW, HIGH = 0.03, 0.2  # hand height above the puck at the grasp / far from it (Meta-World's two heights)
SLOPE = 3.0  # height gained per metre of xy distance beyond GRASP_XY (funnel 3:1)


def funnel_push(obs: np.ndarray) -> np.ndarray:
    """Action [4] (dx, dy, dz, grip) for Meta-World's 39-d push observation (hand, puck, ..., goal)."""
    hand, puck, goal = obs[:3], obs[4:7] + PUCK_OFFSET, obs[-3:]
    d = float(np.linalg.norm(hand[:2] - puck[:2]))
    dz = abs(float(hand[2] - puck[2]))
    if d <= GRASP_XY and dz <= GRASP_Z:
        target = goal
    else:
        target = puck + np.array([0.0, 0.0, np.clip(LOW + SLOPE * max(d - GRASP_XY, 0.0), LOW, HIGH)])
    grip = 0.6 if d <= GRASP_XY and dz <= GRIP_Z else 0.0
    return np.concatenate([np.clip(10.0 * (target - hand), -1.0, 1.0), [grip]]).astype(np.float32)


# Meta-World environment -> the suite's operator for it under `SimConfig.operator = "smooth"`
SMOOTH_OPERATORS = {"push-v3": funnel_push}
OPERATORS = ("metaworld", "smooth")  # SimConfig.operator values (record-sim / eval --operator)
