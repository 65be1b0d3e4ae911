"""World-fixed lights' illumination masks as scoring reads them: over the map's spatial order, with their union
for both sides of each landmark's surface, kept with the map for the last few light sets.

A mask is P_illum of eq. (22)–(26) for one world-fixed light, ``(L,) bool``. The service's cache provides them
(a :data:`MaskProvider`); without one they are cast here (:func:`lidia_core.lights.ordered_illumination_mask`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lidia_core import culling
from lidia_core.errors import InvalidInput
from lidia_core.landmarks import LandmarkMap
from lidia_core.lights import Light, illumination_mask, ordered_illumination_mask
from lidia_core.raycast import Scene

#: A function returning the (L,) bool illumination mask of a world-fixed light; the service passes a cached one.
#: Its masks are in map order, or over ``landmarks.spatially_ordered`` when the provider is marked
#: :func:`spatial` (the order scoring works in: nothing to permute per light set).
MaskProvider = Callable[[Light], np.ndarray]


def spatial(provider: MaskProvider) -> MaskProvider:
    """Mark a mask provider whose masks are over ``landmarks.spatially_ordered``
    (:func:`lidia_core.lights.ordered_illumination_mask`), not in map order."""
    provider.spatial = True
    return provider


def is_spatial(provider: MaskProvider | None) -> bool:
    return bool(getattr(provider, "spatial", False))

def world_masks(
    landmarks: LandmarkMap, scene: Scene | None, lights, masks: MaskProvider | None, ordered: bool = False
) -> tuple:
    """P_illum of each world-fixed light as an ``(L,) bool`` mask; ``masks`` supplies cached ones (in map order,
    or spatially ordered for a :func:`spatial` provider).

    ordered : give the masks over ``landmarks.spatially_ordered`` instead of in map order
    """
    out = []
    reordered = landmarks.spatially_ordered is not landmarks
    given_ordered = is_spatial(masks)
    for light in lights:
        if light.frame == "world":
            if masks is None:
                make = ordered_illumination_mask if ordered else illumination_mask
                out.append(make(landmarks, scene, light))
                continue
            mask = masks(light)
            if not isinstance(mask, np.ndarray) or mask.dtype != bool:
                kind = f"dtype {mask.dtype}" if isinstance(mask, np.ndarray) else type(mask).__name__
                raise InvalidInput("light_masks", f"a mask must be a numpy bool array, got {kind}")
            if mask.shape != (len(landmarks),):
                raise InvalidInput("light_masks", f"mask of shape {mask.shape} for a map of {len(landmarks)} landmarks")
            if not reordered or ordered == given_ordered:
                out.append(mask)
            elif ordered:  # map order → spatial order
                out.append(mask[landmarks.spatial_order])
            else:  # spatial order → map order
                in_map = np.empty_like(mask)
                in_map[landmarks.spatial_order] = mask
                out.append(in_map)
    return tuple(out)


#: Light sets whose ordered masks and union a map keeps (:func:`ordered_world_masks`).
_LIGHT_SETS_KEPT = 4


def ordered_world_masks(landmarks: LandmarkMap, scene: Scene | None, lights, masks: MaskProvider | None):
    """The world lights' masks over ``landmarks.spatially_ordered``, ``(L,) bool`` each, and their union for both
    sides of each surface, ``(2L,) bool`` (:func:`_union`).

    Masks from a provider in map order are permuted: O(L) work that a caller scoring one pose at a time (a
    planner) would pay on every call; a :func:`spatial` provider's are used as they are. The result (and the
    union) is kept with the map for the last few light sets, keyed by the lights and the very mask arrays the
    provider returned (a provider that returns new arrays is recomputed).
    """
    if masks is None or not lights:
        ordered_masks = world_masks(landmarks, scene, lights, masks, ordered=True)
        return ordered_masks, _union(ordered_masks, len(landmarks))
    given = tuple(masks(light) for light in lights)

    def derive():
        served = iter(given)
        replay = lambda light: next(served)  # noqa: E731  (the arrays just fetched, in the provider's order)
        ordered_masks = world_masks(landmarks, scene, lights, spatial(replay) if is_spatial(masks) else replay,
                                    ordered=True)  # fmt: skip
        return ordered_masks, _union(ordered_masks, len(landmarks))

    key = tuple((light.key, id(mask)) for light, mask in zip(lights, given))
    return landmarks.kept("ordered light sets", key, given, derive, _LIGHT_SETS_KEPT)


def kept_nbytes(landmarks: LandmarkMap) -> int:
    """Memory that scoring may keep with a map beyond :attr:`LandmarkMap.nbytes`: the fast visibility mode's
    landmark tree (up to 12 bytes a landmark, on maps it applies to); the ordered masks and union of the last
    ``_LIGHT_SETS_KEPT`` light sets (3 bytes a landmark each, for sets of one light) and their lit, irradiance and
    detectability tables (34 bytes a landmark each); two ordered copies of the normals (24 bytes a landmark each)."""
    tree = 12 * len(landmarks) if len(landmarks) >= culling.FAST_MIN_LANDMARKS else 0
    return tree + (3 + 34) * _LIGHT_SETS_KEPT * len(landmarks) + 2 * 24 * len(landmarks)


def _union(masks, n: int) -> np.ndarray:
    """⋃ of the masks for both sides of each landmark's surface (the paper's rule): ``(2L,) bool``, entry ``2l``
    and ``2l + 1`` for landmark l, the layout of :func:`lidia_core.lights.world_lit_sides`."""
    union = np.zeros(n, dtype=bool)
    for mask in masks:
        union |= mask
    both = np.repeat(union, 2)
    both.setflags(write=False)
    return both


