"""How large an array from the network may be, checked on its declared shape before any array is built.

The largest thing a request carries is one camera image, at most ``MAX_IMAGE_SIDE`` on each side with 3 channels;
a shape is refused when it has more than ``MAX_NDIM`` dimensions or more elements than that image (a size of 0 counts
as 1 here, so ``[0, 2**70]`` is refused, not handed to numpy's reshape).
"""

from __future__ import annotations

from kinrt_edge.core.errors import ObservationError

MAX_IMAGE_SIDE = 4096  # far above any camera here; a bigger "image" is a malformed or hostile request
MAX_NDIM = 8  # a request's arrays have 1 to 3 dimensions
MAX_ELEMENTS = MAX_IMAGE_SIDE * MAX_IMAGE_SIDE * 3
MAX_LIST_ITEMS = 65_536  # a msgpack/JSON list or map: a request's are a few dozen long (numbers travel as arrays)


def checked_shape(shape, key: str) -> tuple[int, ...]:
    """``shape`` as declared by a client -> a tuple of sizes, or one ``ObservationError`` naming ``key``."""
    if not isinstance(shape, list | tuple) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise ObservationError(f"{key}: the shape {shape!r} is not a list of sizes"[:300])
    if len(shape) > MAX_NDIM:
        raise ObservationError(f"{key}: an array of {len(shape)} dimensions; at most {MAX_NDIM}")
    count = 1
    for n in shape:
        count *= max(n, 1)
        if count > MAX_ELEMENTS:  # checked as it grows: 2**70 is never multiplied further
            raise ObservationError(
                f"{key}: an array of shape {tuple(shape)} is over {MAX_ELEMENTS} elements (a {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE} RGB image)"[
                    :300
                ]
            )
    return tuple(shape)
