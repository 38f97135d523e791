"""The project's one exception root and the vision errors.

Every error the controller raises on purpose derives from :class:`CellError`; the real message is
always passed to ``super().__init__`` so ``str(exc)`` says what is wrong and where. The whole tree, each
class with its module (``tests/vision/test_errors.py`` checks this drawing against the classes)::

    CellError                           (vision.errors)        anything the cell reports on purpose
    ├── VisionError                     (vision.errors)        a computation cannot give a trustworthy answer
    │   ├── FileContractError(path=)    (vision.errors)        a file or its arrays break their format's contract
    │   │   ├── FrameError              (vision.errors)        ... of a frame (vision.frame)
    │   │   └── ProfileFileError        (vision.profiles)      ... of a profile recording
    │   ├── NoValidDepth                (vision.errors)        a frame has no usable depth where it is needed
    │   └── CalibrationError            (vision.errors)        no board found, a bad residual, a foreign file
    ├── RecipeError(problems=)          (recipes.errors)       a recipe, cell profile or materials file is bad
    ├── SceneError                      (drivers.world.scene)  a simulated world description is malformed
    ├── FaultSpecError                  (drivers.world.faults) a --fault that cannot be parsed
    ├── DriverError(device=)            (drivers.errors)       a device failed or refused
    │   ├── DeviceError                 (drivers.errors)       a device cannot be built or reached
    │   ├── ConnectionLost              (drivers.errors)       the link dropped, never came up, or was closed
    │   ├── DriverTimeout               (drivers.errors)       the device did not answer in time
    │   ├── ProtocolError(request=, reply=) (drivers.errors)   a garbled or unexpected reply
    │   ├── MotionRefused(pose=)        (drivers.errors)       the robot refuses a motion (limits, reach, tool)
    │   ├── SafetyStop(kind=)           (drivers.errors)       the robot is in a protective or emergency stop
    │   ├── DeviceHalted                (drivers.errors)       a device stopped itself (firmware kill())
    │   ├── DeviceReset                 (drivers.errors)       a device reset mid-session: its state is lost
    │   └── EndOfRecording              (drivers.realsense)    a recording played back has no more frames
    ├── RoutineError                    (states.context)       a state's routine cannot go on (no part, no vacuum)
    ├── RoutingError                    (cell.machine)         a routine's outcome fires no transition (to Fault)
    ├── RunError                        (cell.runs)            a run cannot be started or resumed
    ├── RunFolderBusy                   (cell.runs)            another process owns the run folder
    ├── CalibrationRefused              (cell.calibrate)       cell calibrate ran, and its result is not kept
    ├── ViewError                       (cell.recording)       the view cannot be had as asked (a bad --view URL)
    ├── ReportError                     (cell.html_report)     a run's report cannot be made
    └── UsageError                      (cell.cli)             the command line itself is wrong

Layers below ``cell`` raise these; ``cell.cli`` turns any of them into exit status 2 (bad input) and a
single ``Type: message`` line on stderr. (``cell.stopping.StopRequested``, a stop signal, is a
``KeyboardInterrupt``, not an error of the cell.)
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
