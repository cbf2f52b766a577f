"""Uploaded clips, prepared away from the control loop.

Parsing, checking, retargeting a BVH and the new clip's forward kinematics run in one worker process (at
nice 10), so they hold neither the studio's GIL nor a core the loop needs; the session then appends the
prepared frames (``MotionLibrary.appended``: nothing else is recomputed). One upload is prepared at a time;
a few more wait their turn and any beyond them are answered at once (``UploadBusy``), so that a burst of
uploads neither piles up memory nor goes unanswered. The library's uploads are bounded in number and
frames.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import os
import tempfile
import threading
from pathlib import Path

from bfm.motion.clip import ClipError, MotionClip, load_clip
from bfm.motion.library import FrameTables
from studio.control_loop import background_priority

MAX_UPLOADED_CLIPS = 64
MAX_UPLOADED_FRAMES = 200_000  # about 67 minutes at 50 fps, ~80 MB of library tables
MAX_WAITING = 4  # uploads queued behind the one being prepared


class UploadBusy(RuntimeError):
    """Too many uploads at once: try again shortly (nothing was stored)."""


class LibraryFull(RuntimeError):
    """The library holds as many uploaded clips or frames as it may: delete one first."""


@dataclasses.dataclass
class Prepared:
    clip: MotionClip
    frames: FrameTables  # the clip's packed frames for the library
    report: dict | None  # a BVH's retargeting report
    saved: Path  # the clip written under a hidden name, renamed once it is in the library


def prepare(data: bytes, stem: str, is_bvh: bool, folder: Path) -> Prepared:
    """In the worker: the clip and its library frames; ClipError for anything unusable."""
    from studio.routes.clip_checks import check_bvh, check_clip, check_npz

    report = None
    if is_bvh:
        from bfm.retarget.pipeline import RetargetConfig, retarget_bvh

        check_bvh(data)
        clip, retargeted = retarget_bvh(data, RetargetConfig(name=stem))
        report = retargeted.to_dict()
    else:
        with tempfile.TemporaryDirectory(dir=folder, prefix=".upload-") as tmp:
            path = Path(tmp) / f"{stem}.npz"  # named as uploaded: load_clip's messages name the clip by it
            path.write_bytes(data)
            check_npz(path)
            try:
                clip = load_clip(path)
            except ClipError as exc:
                raise ClipError(str(exc).replace(f"file {path}", f"'{stem}'")) from None
    check_clip(clip)
    clip.name = stem
    frames = FrameTables.of_clip(clip, _worker_kinematics())
    saved = clip.save(folder / f".{stem}.{os.getpid()}.saving.npz")  # hidden: no library loads it yet
    return Prepared(clip, frames, report, saved)


_KINEMATICS = None


def _worker_kinematics():
    global _KINEMATICS
    if _KINEMATICS is None:
        from bfm.motion.library import g1_kinematics

        _KINEMATICS = g1_kinematics()
    return _KINEMATICS


def _worker_start() -> None:
    background_priority(10)
    import torch

    torch.set_num_threads(1)


class Uploads:
    """The upload pipeline of one studio: a worker process (started at the first upload, kept warm), the
    turn-taking, the bounds, and the file under ``folder`` written only once the clip is in the library."""

    def __init__(self, session, folder: Path, max_waiting: int = MAX_WAITING):
        self.session, self.folder = session, folder
        self.max_waiting = max_waiting
        self._turn = threading.Lock()  # one preparation at a time
        self._count = threading.Lock()
        self._in_line = 0
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        # Uploads wait for their turn in threads of their own, never in the server's shared pool.
        self._threads = concurrent.futures.ThreadPoolExecutor(max_waiting + 1, thread_name_prefix="upload")

    def _worker(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None:  # spawn: a fork of a threaded server could inherit a held lock
            self._pool = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start)
        return self._pool

    def check_room(self, extra_frames: int = 0) -> None:
        names, frames = self.session.read(lambda s: (set(s.uploaded), sum(
            c.num_frames for c in s.library.clips if c.name in s.uploaded)))
        if len(names) >= MAX_UPLOADED_CLIPS:
            raise LibraryFull(f"the library holds {len(names)} uploaded clips (at most {MAX_UPLOADED_CLIPS}): "
                              "delete one with DELETE /api/clips/{name}")
        if frames + extra_frames > MAX_UPLOADED_FRAMES:
            raise LibraryFull(f"uploaded clips would hold {frames + extra_frames} frames (at most "
                              f"{MAX_UPLOADED_FRAMES}): delete one with DELETE /api/clips/{{name}}")

    @contextlib.contextmanager
    def slot(self):
        """A place in line for one upload, taken before its body is read: UploadBusy when the line is full."""
        with self._count:
            if self._in_line > self.max_waiting:
                raise UploadBusy(f"{self._in_line} uploads are being prepared or waiting: try again shortly")
            self._in_line += 1
        try:
            yield
        finally:
            with self._count:
                self._in_line -= 1

    async def run(self, data: bytes, stem: str, is_bvh: bool) -> tuple[str, dict | None]:
        """``add`` in one of the uploads' own threads (hold a ``slot`` around it)."""
        return await asyncio.get_running_loop().run_in_executor(self._threads, self.add, data, stem, is_bvh)

    def add(self, data: bytes, stem: str, is_bvh: bool) -> tuple[str, dict | None]:
        """Prepare, add and store one upload (blocking); returns (name, retargeting report or None)."""
        with self._turn:
            self.check_room()
            prepared = self._prepare(data, stem, is_bvh)
            self.check_room(prepared.clip.num_frames)
            return self._store(prepared)

    def _prepare(self, data: bytes, stem: str, is_bvh: bool) -> Prepared:
        try:
            return self._worker().submit(prepare, data, stem, is_bvh, self.folder).result()
        except concurrent.futures.process.BrokenProcessPool:
            self._pool = None  # the worker died (out of memory, killed): the next upload starts another
            raise ClipError("the clip could not be prepared (its worker stopped); try a smaller file") from None

    def _store(self, prepared: Prepared) -> tuple[str, dict | None]:
        try:
            target = self.folder / f"{prepared.clip.name}.npz"
            if target.exists():
                from studio.session import ConflictError

                raise ConflictError(f"a clip named '{prepared.clip.name}' already exists")
            name = self.session.add_clip(prepared.clip, prepared.frames)
            prepared.saved.replace(target)
            return name, prepared.report
        finally:
            prepared.saved.unlink(missing_ok=True)

    def delete(self, name: str) -> None:
        """Remove an uploaded clip from the library and its file (SessionError / ConflictError refuse)."""
        self.session.remove_clip(name)
        (self.folder / f"{name}.npz").unlink(missing_ok=True)

    def close(self) -> None:
        self._threads.shutdown(wait=False, cancel_futures=True)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
