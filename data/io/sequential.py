"""Sequential writes of a large file region past the page cache (``O_DIRECT``), for stores of tens of GB.

Written through the page cache (a memory map or plain writes), a 43.8 GB store goes to disk at the kernel's
write-back rate, and that rate, not the disk, sets the time: on the 2-core CI machine (ext4 on a virtio disk)
``dd if=/dev/zero of=FILE bs=16M count=128 conv=fdatasync`` gives 249 MB/s, the same with ``oflag=direct``
2.7 GB/s.  A store also fills the page cache with pages no one reads again.  :class:`SequentialWriter` appends
bytes from a start offset on: whole 4096-byte blocks through an ``O_DIRECT`` descriptor from an aligned bounce
buffer, the unaligned head and tail of the region through an ordinary descriptor (the two never touch the same
block).  Where ``O_DIRECT`` is not available (another OS, a file system such as tmpfs that refuses it, an
``EINVAL`` on the first write) it writes everything through the ordinary descriptor: the same bytes, slower.
"""

from __future__ import annotations

import mmap
import os

import numpy as np

__all__ = ["SequentialWriter", "aligned_array", "BLOCK", "CHUNK"]

#: Alignment of ``O_DIRECT`` offsets, lengths and buffers (the logical block size of common disks, and the page).
BLOCK = 4096
#: Bytes per direct write (the bounce buffer's size).
CHUNK = 16 << 20


def aligned_array(raw: mmap.mmap, shape, dtype, file_offset: int) -> np.ndarray:
    """An array ``[*shape]`` of ``dtype`` inside ``raw`` (page-aligned memory of at least its size plus
    :data:`BLOCK` bytes) placed so that its bytes bound for the file's aligned blocks lie at aligned addresses
    when it is written at ``file_offset``: :meth:`SequentialWriter.write` then hands them to the disk directly
    instead of through its bounce buffer."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    shift = int(file_offset) % BLOCK
    if shift % dtype.itemsize or len(raw) < shift + nbytes:
        raise ValueError(f"aligned_array: {nbytes} bytes at shift {shift} do not fit a buffer of {len(raw)} bytes "
                         f"as {dtype}")
    return np.frombuffer(raw, dtype=dtype, count=nbytes // dtype.itemsize, offset=shift).reshape(shape)


class SequentialWriter:
    """Append bytes to ``path`` (an existing file of its final size) from byte ``offset`` on.

    ``write(data)`` writes the next ``len(data)`` bytes; ``close()`` writes nothing more, syncs the file and closes
    both descriptors.  ``direct``: False to never try ``O_DIRECT``.  After a write error the writer is unusable.
    """

    def __init__(self, path, offset: int, direct: bool = True):
        self.path = str(path)
        self.pos = int(offset)
        self._fd = os.open(self.path, os.O_WRONLY)
        self._direct_fd = None
        self._buf = None
        if direct and hasattr(os, "O_DIRECT"):
            try:
                self._direct_fd = os.open(self.path, os.O_WRONLY | os.O_DIRECT)
                self._buf = mmap.mmap(-1, CHUNK)  # page-aligned anonymous memory
            except OSError:
                self._direct_fd = None

    @property
    def direct(self) -> bool:
        """Whether whole blocks still go through ``O_DIRECT``."""
        return self._direct_fd is not None

    def _plain(self, data: memoryview) -> None:
        done = 0
        while done < len(data):
            done += os.pwrite(self._fd, data[done:], self.pos + done)
        self.pos += len(data)

    def _drop_direct(self) -> None:
        if self._direct_fd is not None:
            os.close(self._direct_fd)
        self._direct_fd = None

    def write(self, data) -> None:
        """Write the bytes of ``data`` (a C-contiguous array or any buffer) at the current position."""
        view = memoryview(np.ascontiguousarray(data).reshape(-1)).cast("B") if isinstance(data, np.ndarray) \
            else memoryview(data).cast("B")
        if self._direct_fd is None:
            self._plain(view)
            return
        head = min((-self.pos) % BLOCK, len(view))
        if head:
            self._plain(view[:head])
        i = head
        buf = np.frombuffer(self._buf, np.uint8)
        src = np.frombuffer(view, np.uint8)
        zero_copy = (src[i:].ctypes.data % BLOCK == 0) if i < len(src) else False
        while len(view) - i >= BLOCK:
            n = min(CHUNK * (4 if zero_copy else 1), (len(view) - i) // BLOCK * BLOCK)
            if zero_copy:
                chunk = view[i:i + n]  # aligned memory: straight to the disk
            else:
                buf[:n] = src[i:i + n]
                chunk = memoryview(self._buf)[:n]
            try:
                written = os.pwrite(self._direct_fd, chunk, self.pos)
            except OSError:
                # EINVAL: this file system takes no direct writes after all; the rest goes the ordinary way
                self._drop_direct()
                self._plain(view[i:])
                return
            if written != n:  # a short direct write leaves an unaligned position: finish the ordinary way
                self.pos += written
                self._drop_direct()
                self._plain(view[i + written:])
                return
            self.pos += n
            i += n
        if i < len(view):
            self._plain(view[i:])

    def close(self) -> None:
        """Sync the written data to disk and close the descriptors (idempotent)."""
        try:
            if self._fd is not None:
                os.fsync(self._fd)
        finally:
            self._drop_direct()
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
            if self._buf is not None:
                buf, self._buf = self._buf, None
                try:
                    buf.close()
                except BufferError:
                    # a view of it is still alive: the frame of a write that an exception (Ctrl-C) left, kept by
                    # its traceback.  The map is freed with the last view; the descriptors are closed already.
                    pass
