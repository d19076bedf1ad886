"""The one error base class of polar6d. This module imports nothing, so every package may use it.

Every problem with the user's input (a config value, a file, a command-line choice) raises a
``Polar6dError`` or a subclass; the ``polar6d`` CLI catches it once, prints ``polar6d: error: MESSAGE``
on one line and exits with 2. Library callers can catch it as a ``ValueError``.
"""


class Polar6dError(ValueError):
    """A problem with the user's input.

    ``key_path`` names where it is (``objects[1].material.preset``, a file path) or is None; ``reason``
    is the message without it. ``str(err)`` is ``"KEY_PATH: REASON"`` (or just the reason).
    """

    def __init__(self, reason: str, key_path: str | None = None):
        self.reason = reason
        self.key_path = key_path
        super().__init__(f"{key_path}: {reason}" if key_path else reason)

    def __reduce__(self):
        # picklable with both fields (errors cross process boundaries in the generator's pool and Ray)
        return (type(self), (self.reason, self.key_path))


class UserError(Polar6dError):
    """A problem with the user's input found by a command (a flag, a path): printed without a
    traceback, exit code 2."""
