"""Resumable output: a frame writer streaming to its partial file, and the loop checkpoint beside it.

The one resume mechanism of torchsph: ``torchsph run --resume`` (:func:`open_run_file`) and dataset
generation (``torchsph.datasets.generate``) both go through :class:`ResumableOutput`. After each
frame the loop hands out a ``LoopCheckpoint`` (``simulate(on_checkpoint=...)``); :meth:`ResumableOutput.save`
first makes the frames written so far durable (``writer.sync()``), then commits the checkpoint
atomically. A crash between the two leaves one frame more in the partial file than the checkpoint
counts, which a resume drops. Resuming reopens the writer after ``checkpoint.frames`` frames, checks
that its last kept frame is the checkpoint's state, and continues ``simulate(resume_from=checkpoint)``:
frames and steps bitwise those of an uninterrupted run.

A write that fails (a full disk) is an interruption too: :meth:`ResumableOutput.failed` keeps the
partial file and checkpoint when the writer left the file as it was after its last frame (it found
there was no room before writing, ``torchsph.io.h5frames``), and says in one line what was kept
and how to continue.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import time
from pathlib import Path
from typing import Callable, Generic, Protocol, TypeVar

import numpy as np
import torch

import h5py

from torchsph.io.runfile import RunFileWriter, _config_difference, _to_json, partial_path
from torchsph.trajectory import Frame, FrameWriter, LoopCheckpoint, frame_of
from torchsph.trajectory.atomic import (WriteError, failure_reason, remove_dead_temporaries, reserve_space,
                                       temporary_sibling)

__all__ = ["ResumableWriter", "ResumableOutput", "OutputExists", "check_replaceable", "checkpoint_path",
           "open_resumable", "open_run_file"]

logger = logging.getLogger(__name__)


class ResumableWriter(FrameWriter, Protocol):
    """A ``FrameWriter`` whose partial file outlives an interruption (``suspend``) and can be reopened."""

    def suspend(self) -> None: ...

    def last_frame_matches(self, frame: Frame) -> bool:
        """Whether the last stored frame is ``frame`` as this writer stores it."""
        ...


W = TypeVar("W", bound=ResumableWriter)


def checkpoint_path(out: str | os.PathLike[str]) -> Path:
    """The loop checkpoint kept beside the output ``out`` while it is written: ``<out>.resume.pt``."""
    out = Path(out)
    return out.with_name(f"{out.name}.resume.pt")


class ResumableOutput(Generic[W]):
    """A writer and its loop checkpoint file; ``checkpoint`` is where a resumed run continues (else ``None``).

    Pass :meth:`save` as ``simulate(on_checkpoint=...)`` and ``checkpoint`` as ``resume_from``; end with
    :meth:`finish` (commit the output, delete the checkpoint), :meth:`discard` (a blow-up: a resume
    would fail at the same step, keep nothing) or :meth:`interrupt` (keep both for a resume).
    """

    def __init__(self, writer: W, checkpoint_file: Path, checkpoint: LoopCheckpoint | None, *,
                 every: int = 1, min_interval: float = 0.0, partial_file: Path | None = None,
                 resume_hint: str = "rerun with resume=True to continue") -> None:
        self.writer = writer
        self.checkpoint_file = Path(checkpoint_file)
        self.checkpoint = checkpoint
        self.every = every
        self.min_interval = float(min_interval)
        self.partial_file = partial_file
        self.resume_hint = resume_hint
        self.saved_frames = None if checkpoint is None else checkpoint.frames
        self._saved_at = time.monotonic()
        self._pending: LoopCheckpoint | None = None

    def save(self, loop_checkpoint: LoopCheckpoint) -> None:
        """Make the frames so far durable, then commit ``loop_checkpoint`` (which counts them); only at
        every ``every``-th frame (a resume drops the frames written after the last checkpoint).

        With ``min_interval`` > 0, a checkpoint less than that many seconds of wall time after the last
        committed one is held instead (the latest one), and committed by :meth:`interrupt` (a Ctrl-C, a
        failed write): an interruption keeps every frame written, and only a kill or a crash of the
        machine loses up to ``min_interval`` of computing (a resume redoes it, bitwise). The first
        frame's checkpoint is always committed.

        Raises:
            WriteError: the checkpoint could not be written (the previous one is kept).
        """
        if loop_checkpoint.frames % self.every:
            return
        if self.saved_frames is not None and time.monotonic() - self._saved_at < self.min_interval:
            # The loop hands out fresh tensors, but a held checkpoint must not see a later change.
            self._pending = copy.deepcopy(loop_checkpoint)
            return
        self._commit(loop_checkpoint)

    def _commit(self, loop_checkpoint: LoopCheckpoint) -> None:
        self._pending = None
        self.writer.sync()
        try:
            loop_checkpoint.save(self.checkpoint_file)
        except (OSError, RuntimeError) as exc:  # torch.save reports a failed write as a RuntimeError
            reason, number = _why_not_written(self.checkpoint_file, exc)
            raise WriteError(f"could not write the checkpoint {self.checkpoint_file}: {reason}", number) from exc
        self.saved_frames = loop_checkpoint.frames
        self._saved_at = time.monotonic()

    def finish(self) -> None:
        """Commit the output atomically and delete the checkpoint."""
        self.writer.close()
        self.checkpoint_file.unlink(missing_ok=True)

    def discard(self) -> None:
        """Delete the partial output and the checkpoint."""
        self._pending = None
        self.writer.abort()
        self.checkpoint_file.unlink(missing_ok=True)

    def interrupt(self) -> bool:
        """Keep the partial output for a resume if a checkpoint counts its frames (else discard both);
        whether it was kept. A checkpoint held back by ``min_interval`` is committed first where it can
        be (else the last committed one stays)."""
        pending, self._pending = self._pending, None
        if pending is not None and (self.partial_file is None or self.partial_file.exists()):
            try:
                self._commit(pending)
            except (OSError, RuntimeError) as exc:  # no room, or the writer is gone: the last committed one stands
                logger.info("the checkpoint of frame %d was not written (%s); the one of frame %s stands",
                            pending.frames - 1, exc, None if self.saved_frames is None else self.saved_frames - 1)
        if self.checkpoint_file.exists() and (self.partial_file is None or self.partial_file.exists()):
            self.writer.suspend()
            return True
        self.discard()
        return False

    def failed(self, exc: BaseException) -> WriteError:
        """After a write failed with ``exc``: :meth:`interrupt`, and the one-line error saying why, what
        was kept and how to continue (raise it ``from exc``)."""
        kept = self.interrupt()
        reason = (str(exc) if isinstance(exc, WriteError) else
                  f"could not write {self.partial_file or 'the output'}: {failure_reason(exc)[0]}")
        if kept:
            where = "" if self.partial_file is None else f"{self.partial_file} and "
            n = self.saved_frames
            upto = "" if n is None else f" ({n} complete frame{'' if n == 1 else 's'})"
            tail = f"kept {where}{self.checkpoint_file}{upto}: make room, then {self.resume_hint}"
        else:
            tail = "nothing of this run was kept: make room, then rerun"
        return WriteError(f"{reason}; {tail}", getattr(exc, "errno", None))


def _why_not_written(path: Path, exc: BaseException) -> tuple[str, int | None]:
    """The reason a file could not be written at ``path``: ``exc``'s when it names one, else whether the
    disk has room for a file of that size (torch.save's errors do not say)."""
    reason, number = failure_reason(exc)
    if number is not None:
        return reason, number
    probe = temporary_sibling(path.with_name(path.name + ".probe"))
    try:
        fd = os.open(probe, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
    except OSError as probe_exc:
        return failure_reason(probe_exc)
    try:
        reserve_space(fd, max(path.stat().st_size if path.exists() else 0, 1 << 20))
    except OSError as probe_exc:
        return failure_reason(probe_exc)
    finally:
        os.close(fd)
        probe.unlink(missing_ok=True)
    return reason, number


def open_resumable(checkpoint_file: Path, *, resume: bool, has_partial: bool, create: Callable[[], W],
                   reopen: Callable[[int], W], device: torch.device | str | None = None,
                   what: str = "output", every: int = 1, min_interval: float = 0.0, partial_file: Path | None = None,
                   resume_hint: str = "rerun with resume=True to continue") -> ResumableOutput[W]:
    """A new output, or with ``resume`` the interrupted one (its partial file and checkpoint both present).

    Args:
        checkpoint_file: where the loop checkpoint is kept.
        resume: continue an interrupted output if there is one.
        has_partial: whether the writer's partial file exists.
        create: a new writer (an earlier partial file is replaced).
        reopen: the writer reopened after its first ``num_frames`` frames.
        device: where the checkpoint's tensors go (the scene's device).
        what: the output's name in messages.
        every: checkpoint at every ``every``-th frame only.
        min_interval: commit a checkpoint at most every this many seconds of wall time, holding the
            latest one in between (committed at an interruption; ``ResumableOutput.save``).
        partial_file: the writer's partial file (kept by an interruption only while it exists).
        resume_hint: how to continue, in the message of a failed write ("rerun with resume=True ...").

    Raises:
        ValueError: the partial file does not match its checkpoint, or is damaged; both are left as they are.
    """
    checkpoint_file = Path(checkpoint_file)
    remove_dead_temporaries(checkpoint_file)  # of a run killed while checkpointing
    if resume:
        if has_partial and checkpoint_file.exists():
            checkpoint = LoopCheckpoint.load(checkpoint_file, device=device)
            writer = reopen(checkpoint.frames)
            try:
                try:
                    same = writer.last_frame_matches(frame_of(checkpoint.state, checkpoint.spilled, checkpoint.step))
                except OSError as exc:
                    raise ValueError(f"the partial {what} is damaged ({exc}); rerun without resuming") from exc
                if not same:
                    raise ValueError(f"frame {checkpoint.frames - 1} of the partial {what} does not match the "
                                     f"checkpoint {checkpoint_file} (t = {checkpoint.state.time:.6g} s, step "
                                     f"{checkpoint.step}): the files are damaged or from different runs; rerun "
                                     f"without resuming")
            except BaseException:
                writer.suspend()
                raise
            logger.info("resuming %s at t = %.6g s (step %d, frame %d)", what, checkpoint.state.time,
                        checkpoint.step, checkpoint.frames)
            return ResumableOutput(writer, checkpoint_file, checkpoint, every=every, min_interval=min_interval,
                                   partial_file=partial_file, resume_hint=resume_hint)
        missing = " and ".join(name for name, present in (("partial file", has_partial),
                                                          (str(checkpoint_file), checkpoint_file.exists()))
                               if not present)
        logger.info("nothing to resume (no %s): starting %s from t = 0", missing, what)
    # A stale checkpoint must never be paired with the new partial file.
    checkpoint_file.unlink(missing_ok=True)
    return ResumableOutput(create(), checkpoint_file, None, every=every, min_interval=min_interval,
                           partial_file=partial_file, resume_hint=resume_hint)


def open_run_file(out: str | os.PathLike[str], *, particle_type: torch.Tensor, config: dict, resume: bool,
                  device: torch.device | str | None = None, dtype=np.float32,
                  checkpoint_interval: float = 0.0) -> ResumableOutput[RunFileWriter]:
    """The resumable run file at ``out`` (``RunFileWriter``), checkpoint at :func:`checkpoint_path`,
    committed at most every ``checkpoint_interval`` seconds of wall time (``ResumableOutput.save``).

    Raises:
        ValueError: resuming a partial file written with another config (naming the keys), a damaged one,
            or one that does not match its checkpoint; the partial file and checkpoint are kept.
    """
    out = Path(out)
    return open_resumable(
        checkpoint_path(out), resume=resume, has_partial=partial_path(out).exists(),
        create=lambda: RunFileWriter(out, particle_type=particle_type, config=config, dtype=dtype),
        reopen=lambda frames: RunFileWriter.reopen(out, particle_type=particle_type, config=config,
                                                   num_frames=frames),
        device=device, what=f"run file {partial_path(out)}", partial_file=partial_path(out),
        min_interval=checkpoint_interval, resume_hint="rerun the same command with --resume (resume=True) to continue")


class OutputExists(ValueError):
    """A run file (or its picture) exists from another run: replacing it needs ``option``.

    ``reason`` says what differs; :meth:`asking` restates the refusal for another spelling of the option.
    """

    def __init__(self, path: Path, reason: str, option: str = "overwrite=True") -> None:
        self.path = Path(path)
        self.reason = reason
        self.option = option
        super().__init__(f"{path} {reason}; pass {option} to replace it, or write elsewhere")

    def asking(self, option: str) -> "OutputExists":
        return OutputExists(self.path, self.reason, option)


def _stored_run(path: Path) -> tuple[dict, dict | None] | None:
    """The config and ``request`` of a run file, or ``None`` if it is not one that can be read."""
    try:
        with h5py.File(path, "r") as f:
            config = json.loads(_attr_str(f.attrs["config"]))
            summary = json.loads(_attr_str(f.attrs["summary"])) if "summary" in f.attrs else {}
    except (OSError, KeyError, ValueError):
        return None
    return config, summary.get("request") if isinstance(summary, dict) else None


def _attr_str(value: object) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def check_replaceable(out: str | os.PathLike[str], *, config: dict, request: dict, pictures: tuple[Path, ...] = (),
                      overwrite: bool = False, resume: bool = False) -> None:
    """Refuse, before any compute, to replace a run file at ``out`` that another run wrote.

    The same run (the stored config and ``request``, the frame schedule and step limit that shape
    the file, equal to these) is rerun in place: its file is replaced atomically at commit and holds
    the same frames. Anything else at ``out`` (another config, another request, a file that is not a
    run file), and ``pictures`` present where no run file is, is replaced only with ``overwrite``;
    so is an interrupted run's partial file and checkpoint, unless this run ``resume``s it.

    Raises:
        OutputExists: naming what differs.
    """
    out = Path(out)
    if overwrite:
        return
    if not resume and partial_path(out).exists() and checkpoint_path(out).exists():
        # an interrupted run's frames: starting over would throw them away
        raise OutputExists(partial_path(out), "holds an interrupted run that resume=True (--resume) continues")
    if not out.exists():
        for picture in pictures:
            if picture.exists():
                raise OutputExists(picture, f"exists and is not drawn from a run file {out}")
        return
    stored = _stored_run(out)
    if stored is None:
        raise OutputExists(out, "exists and is not a torchsph run file")
    stored_config, stored_request = stored
    wanted = json.loads(_to_json(config, "config"))
    if stored_config != wanted:
        difference = _config_difference(stored_config, wanted)
        raise OutputExists(out, f"was written from another scene or config ({difference})")
    wanted_request = json.loads(_to_json(request, "request"))
    if stored_request != wanted_request:
        if stored_request is None:
            raise OutputExists(out, "was written without a record of its frames and step limit")
        raise OutputExists(out, f"was written with other output settings "
                                f"({_config_difference(stored_request, wanted_request)})")

