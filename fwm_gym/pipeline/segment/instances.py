"""Same-colour instances: one colour's pixels split into objects that keep their identity.

Two links of an acrobot, a ball and a paddle of one colour: the colour alone cannot tell them
apart. The objects of one colour are given a point each (``ObjectSpec.at``); a frame's pixels
of that colour are split into connected components, and the components are matched to the
objects by least total distance (the Hungarian method, :func:`scipy.optimize.linear_sum_assignment`,
where SciPy is installed; else closest pairs first: :func:`assign`) from each object's *prior*: its previous centroid in a sequence, its ``at`` point in the first
frame (or while it has not been seen). A component left over (an object broken in two by a
joint drawn over it) joins the object whose pixels it lies within ``join_px`` of; other
leftovers (noise, something new) belong to no object. Two objects merged into one component
give it to one of them: the other is not visible in that frame (the perception backfills it, or
waits at reset until it is in view).

Example:
    >>> import numpy as np
    >>> core = np.zeros((10, 20), bool); core[2:4, 2:4] = True; core[6:8, 15:18] = True
    >>> parts = split_instances(core, {"left": (0.0, 0.0), "right": (19.0, 9.0)})
    >>> int(parts["left"].sum()), int(parts["right"].sum())
    (4, 6)
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

__all__ = ["assign", "split_instances", "mask_centre"]


def mask_centre(mask: np.ndarray) -> tuple[float, float] | None:
    """``(x, y)`` mean pixel of ``mask``, ``None`` when empty."""
    ys, xs = np.nonzero(mask)
    return None if len(xs) == 0 else (float(xs.mean()), float(ys.mean()))


def assign(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the least total ``cost`` one-to-one matching: SciPy's Hungarian
    method where SciPy is installed (an optional dependency), else closest pairs first."""
    try:
        from scipy.optimize import linear_sum_assignment  # here: scipy.optimize takes seconds to import
    except ImportError:
        rows: list[int] = []
        cols: list[int] = []
        for flat in np.argsort(cost, axis=None, kind="stable"):
            r, c = divmod(int(flat), cost.shape[1])
            if r not in rows and c not in cols:
                rows.append(r)
                cols.append(c)
        return np.asarray(rows, int), np.asarray(cols, int)
    r, c = linear_sum_assignment(cost)
    return np.asarray(r), np.asarray(c)


def split_instances(core: np.ndarray, priors: Mapping[str, tuple[float, float]], join_px: float = 2.0) -> dict[str, np.ndarray]:
    """Split one colour's ``core`` mask ``(H, W)`` bool into one mask per object of ``priors``
    (object name -> the point it is looked for near), as the module docstring says."""
    names = list(priors)
    empty = np.zeros(core.shape, bool)
    n, comp, _, cents = cv2.connectedComponentsWithStats(core.astype(np.uint8), connectivity=8)
    out = {name: empty.copy() for name in names}
    if n <= 1 or not names:
        return out
    points = np.asarray([priors[name] for name in names], float)
    centres = cents[1:]  # (C, 2) x, y of components 1..n-1
    cost = np.hypot(points[:, None, 0] - centres[None, :, 0], points[:, None, 1] - centres[None, :, 1])
    rows, cols = assign(cost)
    taken = set()
    for r, c in zip(rows, cols):
        out[names[r]] = comp == c + 1
        taken.add(c)
    leftovers = [c for c in range(n - 1) if c not in taken]
    if leftovers and join_px > 0:
        # Distance of every pixel to each object's assigned pixels (the leftover joins the nearest).
        dist = {name: cv2.distanceTransform((~out[name]).astype(np.uint8), cv2.DIST_L2, 3) for name in names if out[name].any()}
        for c in leftovers:
            piece = comp == c + 1
            gaps = {name: float(d[piece].min()) for name, d in dist.items()}
            if gaps:
                best = min(gaps, key=lambda k: gaps[k])
                if gaps[best] <= join_px + 1.0:  # distance to the nearest pixel centre: 1 is touching
                    out[best] |= piece
    return out
