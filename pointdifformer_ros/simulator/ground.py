"""The ground: a height field over the corridor around the road (crowned road, curbs, sidewalks, terrain).

Heights are a function of road coordinates, so the surface follows any centreline, slopes
with it, and is consistent where stretches of road meet. The mesh is a lattice in world xy,
built from square tiles near the road: 0.25 m cells over the road and sidewalks (curbs and lane
markings resolve), 1 m cells beyond.
"""
from __future__ import annotations

import numpy as np

from pointdifformer_ros.simulator.meshes import GROUND, Mesh
from pointdifformer_ros.simulator.presets import Preset
from pointdifformer_ros.simulator.road import Projection, Road

_TILE = 16.0  # metres; a multiple of both cell sizes
_FINE, _COARSE = 0.25, 1.0


class Ground:
    """Ground height and surface reflectivity as functions of position, for one preset and seed."""

    def __init__(self, road: Road, preset: Preset, rng: np.random.Generator):
        self.road = road
        self.preset = preset
        self.edge = preset.road_half_width
        self.walk_left, self.walk_right = rng.uniform(*preset.sidewalk, size=2)
        knots = np.asarray(preset.terrain, dtype=np.float64)
        self._knot_d, self._knot_z = knots[:, 0], knots[:, 1]
        # Rolling terrain: a few random plane waves (wavelengths 15-70 m).
        k = rng.uniform(2 * np.pi / 70, 2 * np.pi / 15, 6)
        ang = rng.uniform(0, 2 * np.pi, 6)
        self._wave_k = np.column_stack([k * np.cos(ang), k * np.sin(ang)])
        self._wave_phase = rng.uniform(0, 2 * np.pi, 6)
        self._wave_amp = preset.terrain_relief / np.sqrt(6) * rng.uniform(0.5, 1.5, 6)
        # Asphalt patches (repairs, wear) vary the road's reflectivity at 5-20 m scale.
        self._patch_k = rng.uniform(2 * np.pi / 20, 2 * np.pi / 5, (4, 2)) * rng.choice([-1, 1], (4, 2))
        self._patch_phase = rng.uniform(0, 2 * np.pi, 4)

    def walk(self, d: np.ndarray) -> np.ndarray:
        """Sidewalk width on the side of each lateral offset."""
        return np.where(d >= 0, self.walk_left, self.walk_right)

    def building_line(self, d: np.ndarray) -> np.ndarray:
        """|d| where the sidewalk ends on the side of each lateral offset."""
        return self.edge + self.walk(d)

    def _relief(self, xy: np.ndarray) -> np.ndarray:
        return np.sin(xy @ self._wave_k.T + self._wave_phase) @ self._wave_amp

    def height(self, xy: np.ndarray, proj: Projection | None = None) -> np.ndarray:
        """Ground height (N,) at world xy (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        p = self.road.project(xy) if proj is None else proj
        a = np.abs(p.d)
        crown = self.preset.crown
        z = -crown * np.minimum(a, self.edge)
        gutter = -crown * self.edge + self.preset.curb_height
        sidewalk = gutter + 0.015 * (a - self.edge)
        beyond = a - self.building_line(p.d)
        walk_end = gutter + 0.015 * self.walk(p.d)
        terrain = walk_end + np.interp(beyond, self._knot_d, self._knot_z) + \
            self._relief(xy) * np.clip(beyond / 6.0, 0.0, 1.0)
        z = np.where(a > self.edge, np.where(beyond > 0, terrain, sidewalk), z)
        return p.z + z

    def reflectivity(self, xy: np.ndarray, proj: Projection) -> np.ndarray:
        """Surface reflectivity (N,) of the ground at xy: asphalt, paint, concrete, grass."""
        a = np.abs(proj.d)
        patch = np.sin(xy @ self._patch_k.T + self._patch_phase).mean(axis=1)
        refl = np.where(a <= self.edge, 0.22 + 0.05 * patch,
                        np.where(a <= self.building_line(proj.d), 0.30 + 0.04 * patch, 0.42 + 0.08 * patch))
        for line, dashed in self.preset.markings:
            on = np.abs(a - line) < 0.5 * _FINE
            if dashed:
                on &= np.mod(proj.s, 9.0) < 3.0
            refl = np.where(on, 0.62, refl)
        if self.preset.rain is not None:
            refl = refl * self.preset.rain.wet_ground
        return refl.astype(np.float32)

    def mesh(self, rng: np.random.Generator) -> Mesh:
        """The ground mesh: fine lattice over road + sidewalks, coarse lattice out to the preset extent."""
        fine_reach = self.edge + max(self.walk_left, self.walk_right) + 2.0
        extent = max(self.preset.ground_extent, fine_reach + 1.0)
        parts = [self._lattice(_FINE, 0.0, fine_reach, rng, 0.005),
                 self._lattice(_COARSE, fine_reach - 1.0, extent, rng, 0.03)]
        offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        n = sum(len(p[1]) for p in parts)
        return Mesh(np.concatenate([p[0] for p in parts]),
                    np.concatenate([p[1] + o for p, o in zip(parts, offsets)]),
                    np.concatenate([p[2] for p in parts]),
                    np.zeros(n, np.float32), np.full(n, GROUND, np.uint8))

    def _lattice(self, cell: float, lo: float, hi: float, rng: np.random.Generator,
                 roughness: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lattice cells whose centres lie lo <= |d| <= hi -> (vertices, faces, face reflectivity)."""
        tiles = self._tiles_near_road(hi)
        per = int(round(_TILE / cell))
        local = np.stack(np.meshgrid(np.arange(per), np.arange(per), indexing="ij"), axis=-1).reshape(-1, 2)
        cells = (tiles[:, None, :] * per + local[None]).reshape(-1, 2)
        centers = (cells + 0.5) * cell
        proj = self.road.project(centers)
        a = np.abs(proj.d)
        keep = (a >= lo) & (a <= hi)
        cells, centers = cells[keep], centers[keep]
        proj = Projection(proj.s[keep], proj.d[keep], proj.z[keep])
        corners = np.stack([cells, cells + [1, 0], cells + [1, 1], cells + [0, 1]], axis=1).reshape(-1, 2)
        keys = (corners[:, 0].astype(np.int64) << 32) + (corners[:, 1].astype(np.int64) & 0xFFFFFFFF)
        uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        vxy = corners[first] * cell
        vproj = self.road.project(vxy)
        vz = self.height(vxy, vproj)
        off_road = np.abs(vproj.d) > self.edge + 0.3
        vz = vz + np.where(off_road, roughness * 4, roughness) * rng.standard_normal(len(vz))
        verts = np.column_stack([vxy, vz])
        q = inverse.reshape(-1, 4)
        faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        refl = self.reflectivity(centers, proj)
        return verts, faces, np.concatenate([refl, refl])

    def _tiles_near_road(self, reach: float) -> np.ndarray:
        """Integer tile indices (T, 2) of tiles within ``reach`` (+ a tile diagonal) of the centreline."""
        k = int(np.ceil(reach / _TILE)) + 1
        base = np.floor(self.road.xy[:: max(1, int(_TILE / 2 / self.road.spacing))] / _TILE).astype(np.int64)
        offs = np.stack(np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij"), -1).reshape(-1, 2)
        tiles = np.unique((base[:, None, :] + offs[None]).reshape(-1, 2), axis=0)
        dist = self.road.distance((tiles + 0.5) * _TILE)
        return tiles[dist <= reach + _TILE * 0.75 + self.road.spacing]
