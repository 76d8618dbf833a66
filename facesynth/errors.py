"""Error types shared by every stage.

`ItemError` marks the failure of one item (recorded, the run goes on); `ConfigError` and
`JobError` stop the run before or during work with a message for the user.
"""

from __future__ import annotations


class FacesynthError(Exception):
    """Base of all facesynth errors."""


class ConfigError(FacesynthError):
    """Bad configuration: unknown key, wrong type, missing value, bad manifest."""


class JobError(FacesynthError):
    """A system-level failure of a job (disk full, permission denied, too many failures)."""


class ItemError(FacesynthError):
    """One item failed; `code` is a short machine-readable reason such as ``no_face``.

    Codes used across stages: ``missing_file``, ``empty_file``, ``unreadable_image``,
    ``too_large``, ``too_small``, ``no_face``, ``no_landmarks``, ``bad_landmarks``,
    ``bad_pose_fit``, ``error`` (unexpected exception).
    """

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
