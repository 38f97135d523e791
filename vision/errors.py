"""The project's one exception root and the vision errors.

Every error the controller raises on purpose derives from :class:`CellError`; the real message is
always passed to ``super().__init__`` so ``str(exc)`` says what is wrong and where. The tree::

    CellError                       (vision.errors)    anything the cell reports on purpose
    ├── VisionError                 (vision.errors)    a computation cannot give an answer
    │   ├── FrameError              (vision.errors)    a frame file or array is malformed
    │   ├── NoValidDepth            (vision.errors)    a frame has no usable depth where it is needed
    │   └── CalibrationError        (vision.errors)    no board found, a bad residual, a foreign file
    ├── SceneError                  (drivers.world.scene) a simulated world description is malformed
    ├── DriverError(device=...)     (drivers.errors)   a device failed (later issues)
    └── RecipeError(problems=...)   (recipes.errors)   a recipe, cell profile or materials file is bad

Layers below ``cell`` raise these; ``cell.cli`` turns any of them into exit status 2 (bad input) and a
single ``Type: message`` line on stderr.
"""

from __future__ import annotations


class CellError(Exception):
    """Root of every error the cell controller raises on purpose."""


class VisionError(CellError):
    """A vision computation cannot give a trustworthy answer."""


class FileContractError(VisionError):
    """A file (or its arrays) does not follow its format's contract.

    Parameters
    ----------
    message:
        What is wrong.
    path:
        The file it came from, when there is one; it is put in front of the message.
    """

    def __init__(self, message: str, path: str | None = None) -> None:
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


class FrameError(FileContractError):
    """A frame (file or arrays) does not follow the frame contract (:mod:`vision.frame`)."""


class NoValidDepth(VisionError):
    """A frame (or the region of it that matters) holds no valid depth."""


class CalibrationError(VisionError):
    """A calibration cannot be computed, fails its check, or does not belong to this cell."""
