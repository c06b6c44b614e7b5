"""MuJoCo geoms as rerun 3D primitives, from the simulation state of one time step.

Every geom of a MuJoCo model has a type, a size and a pose in the world (``data.geom_xpos`` and the rotation
matrix ``data.geom_xmat``, valid after ``mj_forward`` or ``mj_kinematics``). This module turns each type into
its rerun archetype, one batch per type:

- capsule (``size = [radius, half-length]``, axis local z): :class:`rerun.Capsules3D`, whose segment runs
  from its translation along local +z, so the translation is ``center - half_length * z_axis``;
- cylinder (same sizes): :class:`rerun.Cylinders3D` (centered);
- box (``size`` = half sizes): :class:`rerun.Boxes3D`;
- sphere and ellipsoid (radii): :class:`rerun.Ellipsoids3D`;
- plane (``size[:2]`` = half extents, 0 meaning infinite): a thin static :class:`rerun.Boxes3D` floor.

Meshes and height fields are not drawn (the suite's three tasks have none).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

#: Half extent of a plane whose MuJoCo size is 0 (infinite), and the half thickness of a drawn plane.
INFINITE_PLANE_HALF_SIZE = 20.0
PLANE_HALF_THICKNESS = 0.005
DRAWN_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsules",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinders",
    int(mujoco.mjtGeom.mjGEOM_BOX): "boxes",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "spheres",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoids",
}
PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SOLID = rr.components.FillMode.Solid


def rotation_quaternions(matrices: np.ndarray) -> np.ndarray:
    """``[N, 4]`` quaternions in rerun's ``xyzw`` order from ``[N, 9]`` row-major rotation matrices."""
    return Rotation.from_matrix(np.asarray(matrices, dtype=np.float64).reshape(-1, 3, 3)).as_quat()


@dataclass(frozen=True)
class GeomGroup:
    """The geoms of one drawn type: their indices in the model, sizes and colours."""

    kind: str
    indices: np.ndarray
    sizes: np.ndarray
    colors: np.ndarray


class BodyGeometry:
    """The drawable geoms of a MuJoCo model, batched by type.

    :param model: the ``MjModel``.
    :param color: one RGBA colour for every geom (e.g. a tint for a predicted "ghost" body); default: the
        model's own geom colours.
    """

    def __init__(self, model: mujoco.MjModel, color: tuple[int, int, int, int] | None = None) -> None:
        self.model = model
        types = np.asarray(model.geom_type)
        rgba = np.clip(np.asarray(model.geom_rgba) * 255.0, 0, 255).astype(np.uint8)
        if color is not None:
            rgba = np.tile(np.array(color, dtype=np.uint8), (len(types), 1))
        self.groups = [
            GeomGroup(
                kind,
                np.flatnonzero(types == geom_type),
                np.asarray(model.geom_size)[types == geom_type],
                rgba[types == geom_type],
            )
            for geom_type, kind in DRAWN_TYPES.items()
            if (types == geom_type).any()
        ]
        self.planes = np.flatnonzero(types == PLANE)
        self.plane_colors = rgba[self.planes]

    @property
    def kinds(self) -> list[str]:
        """The entity names this body logs per step (``capsules``, ``boxes``, ...)."""
        return [group.kind for group in self.groups]

    def archetypes(self, data: mujoco.MjData, offset: np.ndarray | None = None) -> dict[str, rr.AsComponents]:
        """Each drawn type's archetype at the state in ``data`` (after forward kinematics), shifted by ``offset``."""
        shift = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        logged: dict[str, rr.AsComponents] = {}
        for group in self.groups:
            centers = np.asarray(data.geom_xpos)[group.indices] + shift
            matrices = np.asarray(data.geom_xmat)[group.indices]
            quaternions = rotation_quaternions(matrices)
            if group.kind == "capsules":
                axes = matrices.reshape(-1, 3, 3)[:, :, 2]
                half_lengths = group.sizes[:, 1]
                logged[group.kind] = rr.Capsules3D(
                    lengths=2.0 * half_lengths,
                    radii=group.sizes[:, 0],
                    translations=centers - half_lengths[:, None] * axes,
                    quaternions=quaternions,
                    colors=group.colors,
                    fill_mode=SOLID,
                )
            elif group.kind == "cylinders":
                logged[group.kind] = rr.Cylinders3D(
                    lengths=2.0 * group.sizes[:, 1],
                    radii=group.sizes[:, 0],
                    centers=centers,
                    quaternions=quaternions,
                    colors=group.colors,
                    fill_mode=SOLID,
                )
            elif group.kind == "boxes":
                logged[group.kind] = rr.Boxes3D(
                    half_sizes=group.sizes[:, :3],
                    centers=centers,
                    quaternions=quaternions,
                    colors=group.colors,
                    fill_mode=SOLID,
                )
            else:  # spheres (one radius) and ellipsoids (three)
                half_sizes = (
                    np.repeat(group.sizes[:, :1], 3, axis=1)
                    if group.kind == "spheres"
                    else group.sizes[:, :3]
                )
                logged[group.kind] = rr.Ellipsoids3D(
                    half_sizes=half_sizes,
                    centers=centers,
                    quaternions=quaternions,
                    colors=group.colors,
                    fill_mode=SOLID,
                )
        return logged

    def floor(self, data: mujoco.MjData) -> rr.Boxes3D | None:
        """The model's planes as thin boxes (log it once, static); ``None`` when there is no plane."""
        if self.planes.size == 0:
            return None
        sizes = np.asarray(self.model.geom_size)[self.planes]
        half_extents = np.where(sizes[:, :2] > 0, sizes[:, :2], INFINITE_PLANE_HALF_SIZE)
        half_sizes = np.column_stack([half_extents, np.full(len(self.planes), PLANE_HALF_THICKNESS)])
        matrices = np.asarray(data.geom_xmat)[self.planes]
        normals = matrices.reshape(-1, 3, 3)[:, :, 2]
        return rr.Boxes3D(
            half_sizes=half_sizes,
            centers=np.asarray(data.geom_xpos)[self.planes] - PLANE_HALF_THICKNESS * normals,
            quaternions=rotation_quaternions(matrices),
            colors=self.plane_colors,
            fill_mode=SOLID,
        )
