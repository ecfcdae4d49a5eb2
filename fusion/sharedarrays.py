"""Numpy arrays handed to another process through shared memory instead of a pipe.

A summary worker (:mod:`triscan.fusion.summaryworker`) reads the robots' voxels and writes back
the merged map: at 100 robots about 37 MB each way per summary. Through a process pool's pipe
that is pickling, a pipe copy and unpickling on both sides: 120–240 ms for 31 MB on this project's
2-core machine (measured: ``docs/fusion.md``), most of it on the ingest process's interpreter.
Through a shared block it is one ``memcpy`` into the block and views on the other side.

A :class:`SharedBlock` is one block the creating process owns: it is reused from one hand-over to
the next and replaced by a larger one when it is too small (its name changes then: a
:class:`Layout` names the block it describes). Another process reads it with :func:`read_views`
and writes into it with :func:`write_arrays`; it never unlinks it. The block is unlinked by
:meth:`SharedBlock.close`, or by the standard library's resource tracker when the processes end. A
block's pages are allocated when it is made: shared memory too small for it (a container's 64 MB
/dev/shm) is an ``OSError`` there, which the summary answers by summarising in its own process.
Blocks are named ``triscan_<creator's pid>_<random>``: those of a process that is gone (killed with
its resource tracker) are removed by the next one that makes a block (:func:`remove_stale`).

Not thread-safe: one hand-over at a time uses a block.
"""

from __future__ import annotations

import errno
import logging
import os
import secrets
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

#: arrays start at multiples of this many bytes in a block
_ALIGN = 64


@dataclass(frozen=True)
class Layout:
    """Where named arrays lie in a shared block: picklable, a few hundred bytes.

    Attributes
    ----------
    block : str
        The shared memory block's name.
    arrays : tuple of (name, offset, dtype, shape)
        Each array's name, byte offset in the block, dtype string and shape.
    """

    block: str
    arrays: tuple[tuple[str, int, str, tuple[int, ...]], ...]

    @property
    def nbytes(self) -> int:
        """Bytes the arrays occupy, from the first to the end of the last."""
        if not self.arrays:
            return 0
        _, off, dt, shape = self.arrays[-1]
        return off + int(np.dtype(dt).itemsize * int(np.prod(shape, dtype=np.int64)))


def plan(block: str, arrays: Mapping[str, tuple[npt.DTypeLike, tuple[int, ...]]]) -> Layout:
    """The layout of arrays of these dtypes and shapes, in order, in block ``block``."""
    out = []
    off = 0
    for name, (dt, shape) in arrays.items():
        d = np.dtype(dt)
        out.append((name, off, d.str, tuple(int(s) for s in shape)))
        off += -(-d.itemsize * int(np.prod(shape, dtype=np.int64)) // _ALIGN) * _ALIGN
    return Layout(block, tuple(out))


def nbytes_of(arrays: Mapping[str, tuple[npt.DTypeLike, tuple[int, ...]]]) -> int:
    """Bytes a block needs for arrays of these dtypes and shapes."""
    return max(plan("", arrays).nbytes, 1)


def _views(buf: memoryview | None, layout: Layout) -> dict[str, npt.NDArray]:
    if buf is None:
        raise ValueError(f"shared block {layout.block}: closed")
    return {name: np.ndarray(shape, dtype=np.dtype(dt), buffer=buf, offset=off)
            for name, off, dt, shape in layout.arrays}


class _Attached:
    """This process's handles on blocks other processes created, by name, the most recent few (a
    block is replaced by its creator, never resized: a new name; the oldest handles are let go)."""

    KEEP = 4

    def __init__(self) -> None:
        self._open: dict[str, shared_memory.SharedMemory] = {}

    def get(self, name: str) -> shared_memory.SharedMemory:
        shm = self._open.pop(name, None)
        if shm is None:
            shm = shared_memory.SharedMemory(name=name)
            # let go of blocks their creator replaced (unlinked: their memory is freed once nobody maps
            # them), and of the oldest beyond KEEP
            gone = [k for k in self._open if SHM_DIR.is_dir() and not (SHM_DIR / k.lstrip("/")).exists()]
            while len(self._open) - len(gone) >= self.KEEP:
                gone.append(next(k for k in self._open if k not in gone))
            for k in gone:
                try:
                    self._open.pop(k).close()
                except BufferError:  # a view is still alive; the mapping goes with it
                    pass
        self._open[name] = shm  # the most recent last
        return shm


_ATTACHED = _Attached()


def read_views(layout: Layout) -> dict[str, npt.NDArray]:
    """Views (no copy) of the arrays ``layout`` describes, in a block another process created.

    Valid until the creator writes the block again: use them within the hand-over.
    """
    shm = _ATTACHED.get(layout.block)
    if shm.size < layout.nbytes:
        raise ValueError(f"shared block {layout.block}: expected at least {layout.nbytes} bytes, got {shm.size}")
    return _views(shm.buf, layout)


def write_arrays(block: str, arrays: Mapping[str, npt.ArrayLike]) -> Layout:
    """Copy ``arrays`` into block ``block`` (another process created it); returns their layout.

    Raises
    ------
    ValueError
        When the block is too small for them.
    """
    arrs = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    layout = plan(block, {k: (a.dtype, a.shape) for k, a in arrs.items()})
    shm = _ATTACHED.get(block)
    if shm.size < layout.nbytes:
        raise ValueError(f"shared block {block}: expected at least {layout.nbytes} bytes for the arrays, "
                         f"got {shm.size}")
    for (name, view) in _views(shm.buf, layout).items():
        view[...] = arrs[name]
    return layout


class SharedBlock:
    """A shared memory block this process creates and owns, reused across hand-overs, grown when needed."""

    def __init__(self) -> None:
        self._shm: shared_memory.SharedMemory | None = None
        self._release: weakref.finalize | None = None  # unlinks the block, at close or when this goes

    @property
    def name(self) -> str:
        """The current block's name ('' before the first :meth:`reserve`)."""
        return "" if self._shm is None else self._shm.name

    @property
    def size(self) -> int:
        """The current block's size, bytes (0 before the first :meth:`reserve`)."""
        return 0 if self._shm is None else self._shm.size

    def reserve(self, nbytes: int) -> str:
        """Make the block at least ``nbytes`` long (a new block, half again as large, when it is not);
        returns its name."""
        if self._shm is None or self._shm.size < nbytes:
            size = max(int(nbytes), int(1.5 * self.size), 1 << 20)
            self.close()
            _remove_stale_once()
            shm = shared_memory.SharedMemory(name=_new_name(), create=True, size=size)
            try:
                _allocate(shm)
            except OSError:
                _unlink(shm)
                raise
            self._shm = shm
            self._release = weakref.finalize(self, _unlink, shm)
            log.debug("shared block %s: %.1f MB", shm.name, size / 1e6)
        return self._shm.name

    def write_parts(self, parts: Mapping[str, list[npt.NDArray]], dtypes: Mapping[str, npt.DTypeLike],
                    extra: Mapping[str, npt.ArrayLike] | None = None) -> Layout:
        """Write each list of arrays in ``parts`` as one array (their concatenation along axis 0, cast
        to ``dtypes[name]``) without concatenating first, then the arrays of ``extra``; returns the layout."""
        ex = {k: np.ascontiguousarray(v) for k, v in (extra or {}).items()}
        shapes: dict[str, tuple[npt.DTypeLike, tuple[int, ...]]] = {}
        for name, arrs in parts.items():
            rows = sum(len(a) for a in arrs)
            tail = arrs[0].shape[1:] if arrs else ()
            shapes[name] = (dtypes[name], (rows, *tail))
        shapes.update({k: (a.dtype, a.shape) for k, a in ex.items()})
        self.reserve(nbytes_of(shapes))
        assert self._shm is not None
        layout = plan(self._shm.name, shapes)
        views = _views(self._shm.buf, layout)
        for name, arrs in parts.items():
            at = 0
            for a in arrs:
                views[name][at:at + len(a)] = a
                at += len(a)
        for name, a in ex.items():
            views[name][...] = a
        return layout

    def read(self, layout: Layout) -> dict[str, npt.NDArray]:
        """Copies of the arrays ``layout`` describes (written into this block by another process)."""
        if self._shm is None or layout.block != self._shm.name:
            raise ValueError(f"shared block: expected a layout of {self.name or 'a reserved block'}, "
                             f"got one of {layout.block}")
        return {k: v.copy() for k, v in _views(self._shm.buf, layout).items()}

    def close(self) -> None:
        """Unlink the block (another process's views of it stay valid until they close)."""
        release, self._release, self._shm = self._release, None, None
        if release is not None:
            release()


#: the names of this project's blocks: ``triscan_<pid of the creator>_<random>``
PREFIX = "triscan_"
#: where POSIX shared memory blocks appear as files (Linux)
SHM_DIR = Path("/dev/shm")
_swept = False


def _new_name() -> str:
    return f"{PREFIX}{os.getpid()}_{secrets.token_hex(6)}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's: alive
        return True
    return True


def remove_stale(folder: Path = SHM_DIR) -> list[str]:
    """Unlink the blocks of this project whose creator is gone; returns their names.

    A service killed with its resource tracker (``kill -9`` of its process group, an out-of-memory
    kill of its control group) leaves its blocks in ``/dev/shm`` until the machine restarts: about
    70 MB at 100 robots. The next process that makes a block removes them. A block whose creator's
    process id is in use again is left (it may be that process's).
    """
    out: list[str] = []
    try:
        names = [p.name for p in folder.iterdir() if p.name.startswith(PREFIX)]
    except OSError:  # no such folder (not Linux), or not readable
        return out
    for name in names:
        pid = name[len(PREFIX):].split("_", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        try:
            (folder / name).unlink()
            out.append(name)
        except OSError:
            continue
    if out:
        log.warning("removed %d shared memory block(s) left by processes that are gone: %s", len(out),
                    ", ".join(out))
    return out


def _remove_stale_once() -> None:
    global _swept
    if not _swept:
        _swept = True
        remove_stale()


def _allocate(shm: shared_memory.SharedMemory) -> None:
    """Give the block its pages now: a block larger than the shared memory left (a container's
    /dev/shm is 64 MB by default; at 100 robots the summary's two blocks take about 70 MB) is then an
    ``OSError`` here, not a SIGBUS at the first write past the space there is."""
    fd = getattr(shm, "_fd", -1)  # POSIX: the block's file descriptor (Windows: none, nothing to do)
    if fd < 0 or not hasattr(os, "posix_fallocate"):
        return
    try:
        os.posix_fallocate(fd, 0, shm.size)
    except OSError as exc:
        if exc.errno in (errno.EOPNOTSUPP, errno.EINVAL):  # a file system without fallocate: as it is
            return
        raise OSError(exc.errno, f"shared memory: {shm.size / 1e6:.1f} MB not available "
                      f"({exc.strerror}; on Linux /dev/shm holds it: its size is the limit)") from None


def _unlink(shm: shared_memory.SharedMemory) -> None:
    try:
        shm.close()
    except BufferError:  # a view of it is still alive here; the mapping goes when it does
        pass
    try:
        shm.unlink()
    except FileNotFoundError:
        pass
