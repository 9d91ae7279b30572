"""The exceptions a user can fix by changing an input; the CLI prints them as one line and exits 2.

Each stage raises its own subclass of ValueError with a message that names the problem and the fix;
they are collected here so the CLI needs no knowledge of the stages.
"""

from __future__ import annotations


class InputError(ValueError):
    """A user input (file, mesh, image, option) is malformed; the message names it and the fix."""


# ValueError covers ConfigError, StoreError, TransformError, InputError and the stages' own errors,
# all of which subclass it; FileNotFoundError covers paths that do not exist.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError)
