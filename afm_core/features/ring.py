"""A bounded sample buffer across chunks whose readable part is always contiguous.

Samples are addressed by their absolute index since run start. Writes go after the
newest sample; when a write would run past the end of the storage, the retained tail
(in a featurizer: less than one period plus the derivative margin) wraps round to the
front first, so readers get one numpy view, never two pieces to stitch.
"""

from __future__ import annotations

import numpy as np


class RingOverflowError(ValueError):
    """A write that would exceed the buffer's capacity; nothing was written."""


class RingBuffer:
    def __init__(self, capacity: int, dtype: np.dtype | type = np.float32) -> None:
        if capacity <= 0:
            raise ValueError("capacity must be positive")
        self._buf = np.zeros(capacity, dtype=dtype)
        self._off = 0  # storage offset of the oldest retained sample
        self._len = 0  # retained samples
        self.start = 0  # absolute index of the oldest retained sample
        self.wraps = 0  # times the tail was moved to the front
        #: also move it when it is short beside the write (False: only when needed)
        self.compact = True

    @property
    def capacity(self) -> int:
        return self._buf.shape[0]

    @property
    def end(self) -> int:
        """Absolute index one past the newest sample."""
        return self.start + self._len

    def __len__(self) -> int:
        return self._len

    def reset(self, start: int) -> None:
        """Forget everything; the next write begins at absolute index ``start``."""
        self._off, self._len, self.start = 0, 0, start

    def reserve(self, n: int) -> np.ndarray:
        """Room for the next n samples (a view to fill); :meth:`commit` makes them readable."""
        if self._len + n > self.capacity:
            raise RingOverflowError(
                f"{n} samples do not fit: {self._len} retained, capacity {self.capacity}"
            )
        # Move the retained tail to the front when the write would run past the end, and
        # also whenever it is short beside the write (a featurizer keeps under a period):
        # the writes then reuse the same few hundred KiB, which stay in cache, instead of
        # walking cold memory through the whole capacity (0.41 -> 0.37 ms a 262 144-sample
        # chunk of the featurizer here).
        full = self._off + self._len + n > self.capacity
        if self._off and (full or (self.compact and 4 * self._len <= n)):
            self._buf[: self._len] = self._buf[self._off : self._off + self._len]
            self._off = 0
            self.wraps += 1
        at = self._off + self._len
        return self._buf[at : at + n]

    def commit(self, n: int) -> None:
        self._len += n

    def write(self, samples: np.ndarray) -> None:
        self.reserve(len(samples))[:] = samples
        self.commit(len(samples))

    def view(self) -> np.ndarray:
        """Every retained sample, oldest first: view()[i] is absolute index start + i."""
        return self._buf[self._off : self._off + self._len]

    def consume(self, until: int) -> None:
        """Drop the samples before absolute index ``until``."""
        drop = min(max(0, until - self.start), self._len)
        self._off += drop
        self._len -= drop
        self.start += drop
