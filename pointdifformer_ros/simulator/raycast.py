"""Ray casting through Embree (embreex), the engine trimesh's ``ray_pyembree`` wraps.

Rays go to the embreex scene directly rather than through ``RayMeshIntersector.intersects_*``:
that wrapper re-derives hit points from planes and shifts the scene to the mesh's bounding-box
corner, while here distance and primitive id come straight from Embree in a frame centred on
the trajectory, which keeps float32 precise (a few micrometres at 100 m).
"""
from __future__ import annotations

import numpy as np

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.simulator.meshes import Mesh


def _embree():
    import trimesh.ray

    if not trimesh.ray.has_embree:
        raise UserError("the simulator needs Embree ray casting: pip install embreex (trimesh.ray.has_embree is False)")
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    return rtcore_scene, TriangleMesh


class RayCaster:
    """First-hit queries against one triangle mesh; faces keep the mesh's attributes."""

    def __init__(self, mesh: Mesh):
        rtcore_scene, TriangleMesh = _embree()
        self.mesh = mesh
        self.empty = mesh.n_faces == 0
        tri = mesh.vertices[mesh.faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.normals = (normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        if not self.empty:
            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self._scene, vertices=mesh.vertices.astype(np.float32),
                         indices=mesh.faces.astype(np.int32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) float32 (inf on a miss) and face index (N,) int32 (-1 on a miss) of each ray."""
        n = len(origins)
        if self.empty or n == 0:
            return np.full(n, np.inf, np.float32), np.full(n, -1, np.int32)
        res = self._scene.run(np.ascontiguousarray(origins, dtype=np.float32),
                              np.ascontiguousarray(directions, dtype=np.float32), output=1)
        face = res["primID"].astype(np.int32)
        dist = np.where(face >= 0, res["tfar"], np.float32(np.inf)).astype(np.float32)
        return dist, face

    def cast_through(self, origins: np.ndarray, directions: np.ndarray, rng: np.random.Generator,
                     max_layers: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`cast`, but a beam passes a face with that face's pass-through probability
        (glass) and goes on to what lies behind; the distance stays measured from the origin."""
        dist, face = self.cast(origins, directions)
        for _ in range(max_layers):
            hit = np.flatnonzero(face >= 0)
            through = hit[rng.random(len(hit)) < self.mesh.passthrough[face[hit]]]
            if len(through) == 0:
                break
            step = dist[through] + np.float32(1e-3)
            d2, f2 = self.cast(origins[through] + directions[through] * step[:, None], directions[through])
            dist[through] = d2 + step
            face[through] = f2
        return dist, face
