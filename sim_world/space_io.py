"""One pymunk space's physics step with its bodies' velocities in and states out as numpy arrays.

pymunk's batch API (``pymunk.batch.set_space_bodies`` / ``get_space_bodies``) already moves all
bodies of a space in one C call, but each call and ``Space.step`` still build cffi structs and
run Python bookkeeping: about 20 us per space and substep, half of an env-step of the ``small``
preset once there are 32 worlds x 5 substeps per decision. :class:`SpaceStepper` builds those
structs once, binds them to numpy arrays the caller owns, and calls the same C functions
(``cpSpaceEachBody`` with pymunk's batch iterators, ``cpSpaceStep``) directly. The physics is
bit for bit what ``Space.step`` computes (tested); collision callbacks fire as usual.

Not covered: adding or removing bodies or shapes (``Space.step`` would flush those queued from
callbacks; the warehouse never does that) and threaded spaces.
"""

from __future__ import annotations

import numpy as np
import pymunk
import pymunk.batch as pymunk_batch
from pymunk._chipmunk_cffi import ffi, lib

_SET_BODIES = ffi.addressof(lib, "pmSpaceBodySetIteratorFuncBatched")
_GET_BODIES = ffi.addressof(lib, "pmSpaceBodyGetIteratorFuncBatched")
# Rows of slack in the state array: pymunk's C array grows (reallocates) when it fills up,
# which must never happen to memory numpy owns.
STATE_SLACK_ROWS = 4


def body_rows(space: pymunk.Space) -> list[int]:
    """Body ids in the order the batch iterators visit them (the static body included)."""
    ids = pymunk_batch.Buffer()
    pymunk_batch.get_space_bodies(space, pymunk_batch.BodyFields.BODY_ID, ids)
    return np.frombuffer(ids.int_buf(), dtype=np.int64).tolist()


class SpaceStepper:
    """Velocities in, one ``space.step(dt)``, positions and velocities out; see the module doc.

    ``velocity`` (n_bodies, 2) is read before each step; after it ``state`` (n_bodies +
    STATE_SLACK_ROWS, 4) holds x, y, vx, vy per body in :func:`body_rows` order. Both must be
    C-contiguous float64 arrays that outlive the stepper (views into a caller's batch array
    are fine: that is the point).
    """

    def __init__(self, space: pymunk.Space, velocity: np.ndarray, state: np.ndarray):
        n_bodies = len(body_rows(space))
        if velocity.shape != (n_bodies, 2) or state.shape != (n_bodies + STATE_SLACK_ROWS, 4):
            raise ValueError(
                f"space has {n_bodies} bodies: velocity must be ({n_bodies}, 2) and "
                f"state ({n_bodies + STATE_SLACK_ROWS}, 4), got {velocity.shape} "
                f"and {state.shape}"
            )
        for name, arr in (("velocity", velocity), ("state", state)):
            if arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise ValueError(f"{name} must be a C-contiguous float64 array")
        self.space = space  # the C pointer below lives as long as this object
        self._space_ptr = space._space
        self._buffers = (pymunk_batch.Buffer(), pymunk_batch.Buffer())
        self._buffers[0].set_float_buf(velocity)
        self._buffers[1].set_float_buf(state)
        self._set = self._batch(pymunk_batch.BodyFields.VELOCITY, self._buffers[0])
        self._get = self._batch(
            pymunk_batch.BodyFields.POSITION | pymunk_batch.BodyFields.VELOCITY, self._buffers[1]
        )

    @staticmethod
    def _batch(fields, buffer: pymunk_batch.Buffer):  # noqa: ANN205 (a cffi struct pointer)
        data = ffi.new("pmBatchedData *")
        data.fields = fields.value
        data.floatArray = buffer._float_arr
        data.intArray = buffer._int_arr
        return data

    def step(self, dt: float) -> None:
        self._set.floatArray.num = 0  # the set iterator reads from index 0 on
        lib.cpSpaceEachBody(self._space_ptr, _SET_BODIES, self._set)
        lib.cpSpaceStep(self._space_ptr, dt)
        self._get.floatArray.num = 0  # the get iterator appends: write from index 0 again
        lib.cpSpaceEachBody(self._space_ptr, _GET_BODIES, self._get)
