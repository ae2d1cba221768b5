"""Random arena layouts: positions drawn uniformly in a square with keep-out distances.

Two objects ``i`` and ``j`` are compatible when their centres are at least
``keepout_i + keepout_j`` apart (Safety Gym's rule). Each object is drawn uniformly in
``[-extent + keepout, extent - keepout]^2``; a layout that cannot be completed is redrawn from
scratch. All draws come from the generator passed in, so a seeded generator gives one layout.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np


class LayoutError(RuntimeError):
    """Raised when no layout satisfying the keep-out distances was found."""


@dataclasses.dataclass(frozen=True)
class PlacementRequest:
    """``count`` objects named ``name``, each keeping ``keepout`` metres free around it."""

    name: str
    count: int
    keepout: float


def sample_free_position(
    rng: np.random.Generator,
    extent: float,
    keepout: float,
    occupied_positions: np.ndarray,
    occupied_keepouts: np.ndarray,
    max_tries: int = 100,
    batch_size: int = 32,
) -> np.ndarray | None:
    """Draw one position compatible with the occupied ones.

    :param rng: random generator (the environment's ``np_random``).
    :param extent: half-width of the placement square.
    :param keepout: keep-out radius of the new object.
    :param occupied_positions: ``(N, 2)`` centres already placed.
    :param occupied_keepouts: ``(N,)`` their keep-out radii.
    :param max_tries: number of candidate positions to try.
    :param batch_size: candidates drawn per call to the generator.
    :return: ``(2,)`` position, or ``None`` when every candidate collided.
    """
    half_width = max(extent - keepout, 0.0)
    tried = 0
    while tried < max_tries:
        candidates = rng.uniform(-half_width, half_width, size=(batch_size, 2))
        if occupied_positions.shape[0] == 0:
            return candidates[0]
        distances = np.linalg.norm(candidates[:, None, :] - occupied_positions[None, :, :], axis=-1)
        valid = np.all(distances >= occupied_keepouts[None, :] + keepout, axis=1)
        if valid.any():
            return candidates[int(np.argmax(valid))]
        tried += batch_size
    return None


def sample_layout(
    rng: np.random.Generator,
    extent: float,
    requests: Sequence[PlacementRequest],
    max_layout_tries: int = 100,
    max_object_tries: int = 100,
) -> dict[str, np.ndarray]:
    """Draw positions for every requested object, in the order given.

    :param rng: random generator (the environment's ``np_random``).
    :param extent: half-width of the placement square.
    :param requests: what to place.
    :param max_layout_tries: full redraws before giving up.
    :param max_object_tries: candidate positions per object before redrawing the layout.
    :return: for each request name, an ``(count, 2)`` array of positions.
    :raises LayoutError: when no compatible layout was found.
    """
    for _ in range(max_layout_tries):
        positions = np.zeros((0, 2))
        keepouts = np.zeros(0)
        layout: dict[str, np.ndarray] = {}
        complete = True
        for request in requests:
            placed = []
            for _ in range(request.count):
                position = sample_free_position(rng, extent, request.keepout, positions, keepouts, max_object_tries)
                if position is None:
                    complete = False
                    break
                placed.append(position)
                positions = np.vstack([positions, position[None, :]])
                keepouts = np.append(keepouts, request.keepout)
            if not complete:
                break
            layout[request.name] = np.array(placed).reshape(request.count, 2)
        if complete:
            return layout
    raise LayoutError(f"no layout with keep-out distances found in {max_layout_tries} tries: {list(requests)}")
