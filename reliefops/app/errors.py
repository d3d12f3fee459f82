"""The errors of the application layer (scene files, dataset specs, output checks)."""

from __future__ import annotations

__all__ = ["SceneError"]


class SceneError(ValueError):
    """A scene file is malformed: the message names the file, the key and the fix."""
