"""What `render` takes from the landmarks stage besides the 68 points: the face's pose, its
confidence and which points that side of the face shows (`InputPose`), and how it uses them:
the shown points alone go into the PnP (`camera.fit_visible`), the pose model's yaw picks the
side to mirror to (`side_yaw`), ``min_pose_confidence`` refuses doubtful poses
(`check_confidence`), and ``frontalize`` adds the frontal view for turned inputs
(`frontalize_targets`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import ibug
from ..errors import ItemError

SIDE_MIN_YAW = 10.0  # below this |yaw| the pose model's side is not trusted over the PnP's


@dataclass
class InputPose:
    """The landmarks stage's pose of one face.

    Attributes:
        yaw, pitch, roll: degrees (tables' convention), NaN when unknown.
        confidence: 0..1, NaN when no pose model ran.
        visible: bool (68,) the points that side of the face shows, or None (all).
    """

    yaw: float = math.nan
    pitch: float = math.nan
    roll: float = math.nan
    confidence: float = math.nan
    visible: np.ndarray | None = None

    @property
    def known(self) -> bool:
        return math.isfinite(self.yaw)

    def flipped(self) -> InputPose:
        """The pose of the mirrored photo (yaw and roll negated, visibility permuted)."""
        vis = None if self.visible is None else np.asarray(self.visible, bool)[ibug.FLIP_PERMUTATION]
        return InputPose(-self.yaw, self.pitch, -self.roll, self.confidence, vis)


# degrees: a view over max_unseen turned this much less than a photo turned frontalize_max_yaw or more
# (the 22- and 40-degree views of a profile) is not written; the 55-degree view of a full profile is
MAX_TURN_BACK = 40.0


def check_confidence(pose: InputPose | None, min_confidence: float) -> None:
    """Raise ItemError ``unreliable_landmarks`` when the recorded confidence is below the bound."""
    if pose is None or min_confidence <= 0 or not math.isfinite(pose.confidence):
        return
    if pose.confidence < min_confidence:
        raise ItemError("unreliable_landmarks", f"the landmarks' pose confidence {pose.confidence:.2f} is below "
                        f"render.min_pose_confidence = {min_confidence}")


def side_yaw(pnp_yaw: float, pose: InputPose | None) -> float:
    """The yaw whose sign decides mirroring: the pose model's when it reads a clearly turned
    face (a frontal-shaped layout can fool the PnP's sign), else the PnP's."""
    if pose is not None and pose.known and abs(pose.yaw) >= SIDE_MIN_YAW:
        return pose.yaw
    return pnp_yaw


def frontalize_targets(abs_yaw: float, targets: list[tuple], poses: list[tuple], min_yaw: float,
                       max_yaw: float = 91.0) -> list[tuple]:
    """`targets` plus the frontal pose (0, 0, 0) for inputs with `min_yaw` <= |yaw| < `max_yaw`
    (when baked)."""
    frontal = [p for p in poses if all(abs(a) < 0.51 for a in p)]
    if not min_yaw <= abs_yaw < max_yaw or not frontal or frontal[0] in targets:
        return targets
    return [frontal[0]] + list(targets)
