"""Exceptions that the CLI turns into exit codes.

`InputError` (exit 2) is the user's to fix: a bad photo folder, a bad flag, a bad file.
Anything else raised inside a stage is an internal error (exit 1). Both are reported
with the name of the stage they came from.
"""


class IbrError(Exception):
    """Base class of the errors ibr reports without a traceback."""

    exit_code = 1


class InputError(IbrError):
    """Bad input or usage: the message names the file or option and the reason."""

    exit_code = 2


class LockedError(InputError):
    """The workdir is held by another ibr process."""


class StageFailed(IbrError):
    """A stage raised; carries the stage name and the original exception."""

    def __init__(self, stage: str, cause: BaseException):
        self.stage = stage
        self.cause = cause
        self.exit_code = cause.exit_code if isinstance(cause, IbrError) else 1
        super().__init__(f"stage {stage}: {cause}")


class StageInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM arrived while `stage` ran; nothing of it was published."""

    def __init__(self, stage: str | None, signum: int):
        self.stage = stage
        self.signum = signum
        super().__init__(stage, signum)


class Terminated(KeyboardInterrupt):
    """Raised by the SIGTERM handler (pipeline.cli), handled like Ctrl-C."""

    signum = 15
