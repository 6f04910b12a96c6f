"""Retarget many files in worker processes; the caller writes the library.

Each worker builds one `Retargeter` and one `BatchedFK` and turns a file into the library's
per-frame fields (`library_frames`: resampling, forward kinematics, velocities), so the parent
only appends arrays. Results come back in job order (deterministic libraries); a failing file
gives a result with its reason and frame instead of stopping the others.

Stopping. Ctrl-C, SIGTERM and SIGHUP are the parent's to handle (it commits the clips done, then
stops the pool), but they often reach the workers too: a terminal sends Ctrl-C and SIGHUP to the
whole process group, Slurm signals every process of a job. A worker that died of one would leave
its clip's result missing, and the pool waiting for it, so workers ignore SIGINT and SIGHUP, and
SIGTERM until the parent is stopping the pool (which it does with SIGTERM) or is gone.

A worker that dies anyway (killed for memory, a crash in a native library) loses the clip it was
on, and `multiprocessing.Pool` would wait for that result forever (the pool replaces the worker,
not its task). So each worker writes its pid into a shared slot of the job before starting it,
and the parent, while it waits for a result, checks that the process on it is still there: if
not, that clip is reported failed ("the worker process died") and the others go on.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ..motionlib.robot import BatchedFK
from ..motionlib.trajectory import RobotTrajectory, library_frames
from .io import HumanMotion, MotionFileError, NotAMotionError, SourceRange, read_motion
from .pipeline import RetargetConfig, Retargeter


@dataclass(frozen=True)
class ClipJob:
    """One file to retarget as clip `name`; fmt forces a format; body_model: see read_motion;
    source_range: the seconds of the file to retarget (default all of it); motion: the source
    already read (a generated test-set variant: `path` then only names where it came from)."""

    path: Path
    name: str
    fmt: str | None = None
    body_model: Path | None = None
    source_range: SourceRange = SourceRange()
    motion: HumanMotion | None = None


@dataclass
class RetargetResult:
    """status: "ok", "failed" or "skipped" (not a motion). For "ok": traj (quality attached) and
    frames (library fields at the library rate). error / frame: why and where it failed (frame
    None when not tied to one). times: stage -> seconds. source_frames: frames read."""

    job: ClipJob
    status: str
    traj: RobotTrajectory | None = None
    frames: dict | None = None
    error: str = ""
    frame: int | None = None
    times: dict = field(default_factory=dict)
    source_frames: int = 0


class _Worker:
    def __init__(self, config: RetargetConfig, library_fps: float):
        self.retargeter = Retargeter(config)
        robot = self.retargeter.robot
        self.fk = BatchedFK(robot.model, robot.cfg)
        self.library_fps = library_fps

    def __call__(self, job: ClipJob) -> RetargetResult:
        t0 = time.perf_counter()
        try:
            human = (
                job.motion
                if job.motion is not None
                else read_motion(job.path, job.name, job.fmt, job.body_model)
            )
            human = job.source_range.crop(human)
        except NotAMotionError as exc:
            return RetargetResult(job, "skipped", error=str(exc))
        except MotionFileError as exc:
            return RetargetResult(job, "failed", error=str(exc), frame=exc.frame)
        t1 = time.perf_counter()
        try:
            traj, times = self.retargeter.retarget(human, self.library_fps)
            traj.validate(self.retargeter.robot.cfg.num_joints)
            t2 = time.perf_counter()
            frames = library_frames(traj, self.library_fps, self.fk)
        except MotionFileError as exc:
            return RetargetResult(
                job, "failed", error=str(exc), frame=exc.frame, source_frames=human.num_frames
            )
        except (
            Exception
        ) as exc:  # one clip's bug must not stop the others: report it with its cause
            where = traceback.extract_tb(exc.__traceback__)[-1]
            return RetargetResult(
                job,
                "failed",
                error=f"{job.path}: {type(exc).__name__}: {exc} "
                f"({Path(where.filename).name}:{where.lineno})",
                source_frames=human.num_frames,
            )
        times = {"read": t1 - t0, **times, "resample_fk": time.perf_counter() - t2}
        return RetargetResult(
            job, "ok", traj=traj, frames=frames, times=times, source_frames=human.num_frames
        )


_worker: _Worker | None = None
_stopping = None  # the parent's Event, set before it terminates the pool
_parent = 0  # the parent's pid
_started = None  # shared (jobs,) int array: pid of the worker that took each job, 0: none yet
POLL_S = 0.5  # s between checks that the worker on the awaited clip is alive


def _init(config: RetargetConfig, library_fps: float, stopping, started) -> None:
    global _worker, _stopping, _parent, _started
    _stopping, _parent, _started = stopping, os.getppid(), started
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent's (module docstring)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    _worker = _Worker(config, library_fps)


def _on_sigterm(signum, frame) -> None:
    if _stopping.is_set() or os.getppid() != _parent:
        os._exit(128 + signum)


def _run(index: int, job: ClipJob) -> RetargetResult:
    _started[index] = os.getpid()
    return _worker(job)


def _gone(pid: int) -> bool:
    """The process `pid` no longer exists (a dead pool worker is reaped by the pool's own thread
    within ~0.1 s; until then it is a zombie and counts as there)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's process took the pid: ours is gone
        return True
    return False


def _died(job: ClipJob, pid: int) -> RetargetResult:
    return RetargetResult(
        job,
        "failed",
        error=f"{job.path}: the worker process (pid {pid}) died while retargeting it (killed, "
        "e.g. for memory, or a crash in a native library); the other clips went on: retry this "
        "one alone (--jobs 1) to see its error",
    )


def retarget_jobs(
    jobs: list[ClipJob], config: RetargetConfig, library_fps: float, workers: int = 1
) -> Iterator[RetargetResult]:
    """Results of `jobs` in order; `workers` > 1 uses that many processes."""
    if workers <= 1 or len(jobs) <= 1:
        worker = _Worker(config, library_fps)
        for job in jobs:
            yield worker(job)
        return
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    stopping = ctx.Event()
    started = ctx.Array("i", len(jobs), lock=False)
    pool = ctx.Pool(
        min(workers, len(jobs)),
        initializer=_init,
        initargs=(config, library_fps, stopping, started),
    )
    lost = False  # a worker died with a job: the pool would wait for that result forever
    try:
        pending = [pool.apply_async(_run, (i, job)) for i, job in enumerate(jobs)]
        for i, (job, result) in enumerate(zip(jobs, pending)):
            while True:
                try:
                    yield result.get(timeout=POLL_S)
                    break
                except mp.TimeoutError:
                    pid = started[i]
                    if pid and not result.ready() and _gone(pid):
                        lost = True
                        yield _died(job, pid)
                        break
        if lost:
            raise _Lost
        # Every result is in: the workers exit on the pool's end-of-work sentinels. Not
        # `terminate()` here: it drains the task queue while the sentinels are still on their way
        # and holds its lock, and a worker left waiting on that lock hung the pool's shutdown
        # (seen about once in ten two-clip runs).
        pool.close()
        pool.join()
    except BaseException as exc:  # stopped early (an error, Ctrl-C, dropped results) or lost
        stopping.set()
        pool.terminate()
        pool.join()
        if not isinstance(exc, _Lost):
            raise


class _Lost(Exception):
    """A worker died with a job: the pool is terminated, not joined."""
