"""Running a stage in a child process, so that native code which aborts the process (COLMAP
on a failed write, a crash in Open3D) becomes a clear error instead of taking the run down,
and so that an interrupt stops the stage at once.

The parent writes the stage's context as JSON to the child's stdin (`python -m
pipeline.core.isolate`); the child rebuilds it from the registry, runs the stage and
reports progress, messages and its result as JSON lines on a pipe of its own. A child that
dies without a result is reported with the signal that killed it; where the workdir's
disk is nearly full, as "no space left".
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

from .cache import Artifact
from .errors import InputError
from .progress import track

LOW_SPACE = 32 * 2**20  # bytes: below this, a native abort is taken for a full disk


def _artifact_json(a: Artifact) -> list:
    return [a.stage, a.key, str(a.path), a.meta]


def run_in_child(stage, ctx) -> dict:
    """Run `stage` (pipeline.core.stage.Stage) on `ctx` in a child process; returns the
    stage's data. Messages and progress are relayed to ctx.progress."""
    from .params import params_dict

    spec = {
        "stage": stage.name,
        "method": ctx.method.name if ctx.method else None,
        "params": params_dict(ctx.params),
        "inputs": {k: _artifact_json(a) for k, a in ctx.inputs.items()},
        "out": str(ctx.out),
        "source": str(ctx.source) if ctx.source else None,
        "fingerprint": ctx.fingerprint,
        "scratch": str(ctx.scratch) if ctx.scratch else None,
    }
    read_fd, write_fd = os.pipe()
    env = dict(os.environ, IBR_CHILD_FD=str(write_fd))
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.core.isolate"], stdin=subprocess.PIPE, pass_fds=(write_fd,), env=env)
    os.close(write_fd)
    tasks: dict[int, object] = {}
    result = None
    try:
        proc.stdin.write(json.dumps(spec).encode())
        proc.stdin.close()
        buf = b""
        with os.fdopen(read_fd, "rb", buffering=0) as pipe:
            while True:
                ready, _, _ = select.select([pipe], [], [], 0.2)
                if not ready:
                    if proc.poll() is not None:
                        break
                    continue
                chunk = pipe.read(65536)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    msg = json.loads(line)
                    result = _relay(msg, ctx, tasks) or result
        proc.wait()
    except BaseException:
        _stop(proc)
        raise
    finally:
        for t in tasks.values():
            t.done()
    if result is not None and result["t"] == "result":
        return result["data"]
    if result is not None and result["t"] == "error":
        if result["kind"] == "input":
            raise InputError(result["message"])
        err = RuntimeError(result["message"])
        err.ibr_traceback = result.get("traceback", "")  # type: ignore[attr-defined]
        raise err
    raise _death(stage.name, proc.returncode, ctx.out)


def _relay(msg: dict, ctx, tasks: dict):
    t = msg["t"]
    if t == "info":
        ctx.info(msg["m"])
    elif t == "warn":
        ctx.warn(msg["m"])
    elif t == "task":
        tasks[msg["id"]] = ctx.progress.task(msg["d"], msg["n"])
    elif t == "adv" and msg["id"] in tasks:
        tasks[msg["id"]].advance(msg["n"], msg.get("d"))
    elif t == "done" and msg["id"] in tasks:
        tasks.pop(msg["id"]).done()
    elif t in ("result", "error"):
        return msg
    return None


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _death(stage: str, code: int, out: Path) -> Exception:
    """The error for a child that exited with `code` and no result."""
    free = shutil.disk_usage(out.parent if out.parent.exists() else "/").free
    if free < LOW_SPACE:
        return InputError(f"no space left on the device of {out.parent} ({free / 2**20:.1f} MB free) while {stage} ran; free some space and run again")
    if code < 0:
        name = signal.Signals(-code).name
        why = "killed, perhaps for memory" if -code == signal.SIGKILL else "native code aborted it"
        return RuntimeError(f"the {stage} stage's process died with {name} ({why}); nothing was published")
    return RuntimeError(f"the {stage} stage's process exited with status {code} and no result; nothing was published")


# -- the child --------------------------------------------------------------------------


class _Wire:
    """What the stage in the child uses in place of StageProgress: it writes messages."""

    def __init__(self, fd: int):
        self._out = os.fdopen(fd, "wb", buffering=0)
        self._next = 0
        self.warnings: list[str] = []

    def send(self, **msg) -> None:
        self._out.write((json.dumps(msg) + "\n").encode())

    def task(self, description: str, total=None):
        self._next += 1
        self.send(t="task", id=self._next, d=description, n=total)
        return _WireTask(self, self._next)

    def track(self, iterable, description: str, total=None):
        return track(self, iterable, description, total)

    def info(self, message: str) -> None:
        self.send(t="info", m=message)

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        self.send(t="warn", m=message)

    def close(self) -> None:
        pass


class _WireTask:
    def __init__(self, wire: _Wire, id_: int):
        self.wire, self.id = wire, id_

    def advance(self, n: float = 1.0, description: str | None = None) -> None:
        self.wire.send(t="adv", id=self.id, n=n, d=description)

    def done(self) -> None:
        self.wire.send(t="done", id=self.id)


def _die_with_parent() -> None:
    """Linux: the kernel kills this process when its parent dies (even by SIGKILL), so a
    killed run leaves no stage working on in the background."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:  # the parent is already gone
        sys.exit(1)


def pause_for_fault_tests(variable: str, stage: str) -> None:
    """Sleep where the environment variable `variable` is `<stage>:<seconds>` for this
    stage (tests/test_faults.py): IBR_FAULT_PAUSE between a stage's writing and its
    publishing, IBR_CHILD_PAUSE in a stage's child after its work, so that a fast stage is
    not over before the test's signal."""
    spec = os.environ.get(variable, "")
    if spec.partition(":")[0] == stage:
        time.sleep(float(spec.partition(":")[2] or 0))


def child_main() -> int:
    _die_with_parent()
    from .errors import IbrError
    from .params import build_params
    from .registry import get_method, stages
    from .stage import StageContext

    spec = json.loads(sys.stdin.read())
    wire = _Wire(int(os.environ["IBR_CHILD_FD"]))
    try:
        stage = stages()[spec["stage"]]
        ctx = StageContext(
            stage=stage.name,
            params=build_params(stage.name, stage.params, spec["params"]),
            inputs={k: Artifact(s, key, Path(p), meta) for k, (s, key, p, meta) in spec["inputs"].items()},
            out=Path(spec["out"]),
            progress=wire,  # type: ignore[arg-type]
            source=Path(spec["source"]) if spec["source"] else None,
            method=get_method(spec["method"]) if spec["method"] else None,
            fingerprint=spec["fingerprint"],
            scratch=Path(spec["scratch"]) if spec["scratch"] else None,
        )
        data = stage.run(ctx) or {}
        pause_for_fault_tests("IBR_CHILD_PAUSE", stage.name)
        wire.send(t="result", data=data)
    except IbrError as e:
        wire.send(t="error", kind="input", message=str(e))
    except OSError as e:
        if e.errno == 28:  # ENOSPC
            wire.send(t="error", kind="input", message=f"no space left on the device writing {e.filename or spec['out']}; free some space and run again")
        else:
            wire.send(t="error", kind="internal", message=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    except Exception as e:  # noqa: BLE001 - reported to the parent
        wire.send(t="error", kind="internal", message=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    return 0


if __name__ == "__main__":
    sys.exit(child_main())
