"""The errors of the application layer (scene files, dataset specs, output checks), in a
module of their own so that every app module can raise them without an import cycle."""

from __future__ import annotations

__all__ = ["SceneError"]


class SceneError(ValueError):
    """A scene file is malformed: the message names the file, the key and the fix.

    ``errors`` holds every problem found, one line each; the message is those lines joined
    by newlines (one line for a single problem)."""

    def __init__(self, errors: str | list[str]):
        errors = [errors] if isinstance(errors, str) else list(errors)
        super().__init__("\n".join(errors))
        self.errors = errors
