"""Test helper process: ``scalecomm record`` that signals itself in the middle of a chunk.

CI once lost a whole chunk on Ctrl-C: the bag held 197 messages fewer than the recorder said
it wrote. mcap's writer empties the chunk's buffer before it compresses it; a KeyboardInterrupt
raised there left the chunk's messages counted but gone. Here the signal lands exactly there,
on the ``--interrupt-at``-th chunk: SIGINT (or SIGTERM) sent from inside the compression of the
chunk, and the compression held until the signal has been handled.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import mcap.writer

from scalecomm_ros.recorder import main


def _interrupting(compress, at: int, sig: int):
    calls = 0

    def interrupted_compress(data: bytes, *args, **kwargs) -> bytes:
        nonlocal calls
        calls += 1
        if calls == at:
            os.kill(os.getpid(), sig)
            # Python runs its handler at the next bytecode of the main thread; a sleep is where a
            # KeyboardInterrupt would be raised, inside the chunk's write.
            for _ in range(20):
                time.sleep(0.05)
        return compress(data, *args, **kwargs)

    return interrupted_compress


if __name__ == "__main__":
    argv = sys.argv[1:]
    at = int(argv.pop(argv.index("--interrupt-at") + 1))
    argv.remove("--interrupt-at")
    sig = signal.Signals[argv.pop(argv.index("--signal") + 1)]
    argv.remove("--signal")
    zstd = mcap.writer.zstandard
    zstd.compress = _interrupting(zstd.compress, at, sig)
    sys.exit(main(argv))
