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


class JobInterrupted(JobError):
    """The job was stopped by a signal (`signum`: SIGINT from Ctrl-C, SIGTERM from a scheduler's
    preemption or time limit); finished work is kept."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum = signum


class ItemError(FacesynthError):
    """One item failed; `code` is a short machine-readable reason such as ``no_face``.

    Codes used across stages: ``missing_file``, ``not_a_file`` (a folder, FIFO, device, ...),
    ``symlink_loop``, ``unreadable_file``, ``empty_file``, ``unreadable_image``, ``too_large``
    (bytes or pixels), ``too_small``, ``no_face``, ``no_landmarks``, ``bad_landmarks``,
    ``unreliable_landmarks`` (landmarks that cannot be trusted for the face's pose),
    ``bad_pose_fit``, ``unseen_face`` (every target view needs a part of the face the photo does not
    show), ``unsafe_output_path``, ``worker_crashed``, ``timed_out`` (``run.item_timeout``),
    ``out_of_memory``, ``error``
    (unexpected exception).
    """

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def excerpt(text: str | bytes, limit: int = 40) -> str:
    """A short, escaped quote of untrusted input for an error message: at most `limit`
    characters of it, control and non-ASCII characters escaped (``repr`` style), so a message
    never carries a file's content or a terminal escape sequence."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "backslashreplace")
    short = text[:limit]
    quoted = short.encode("ascii", "backslashreplace").decode("ascii")
    quoted = "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in quoted)
    return f"'{quoted}'" + ("..." if len(text) > limit else "")
