"""Procedural scenes along a road: facades, yards, street furniture, vegetation, parked and moving cars.

Objects are laid out in road coordinates (s along the centreline, d to the left) and checked
against the whole centreline, so nothing intrudes on the road where it bends or loops. The
static part becomes one mesh built once per sequence; moving cars are :class:`Actor` s posed
per time.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointdifformer_ros.simulator import meshes as M
from pointdifformer_ros.simulator.ground import Ground
from pointdifformer_ros.simulator.meshes import Mesh, MeshBuilder
from pointdifformer_ros.simulator.presets import Preset
from pointdifformer_ros.simulator.road import Road

_LEAF_SIZE = 0.32
_CROWN_LEAVES_PER_M3 = 6.0
_HEDGE_LEAVES_PER_M3 = 22.0


@dataclass
class Actor:
    """A moving car: mesh in its own frame (x forward), lane offset ``d`` and arc length over time.

    ``s(t) = s0 + speed * t`` (speed < 0 drives against the centreline direction), or, for a lead
    car, ``s(t) = s_ego(t) + gap``.
    """

    mesh: Mesh
    d: float
    s0: float
    speed: float
    lead_gap: float | None = None

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.mesh.vertices[:, :2], axis=1).max())


class Scene:
    """Static mesh + actors along a road; ``ego_s`` maps time to the ego's arc length (for lead cars)."""

    def __init__(self, road: Road, ground: Ground, static: Mesh, actors: list[Actor],
                 ego_times: np.ndarray, ego_s: np.ndarray):
        self.road = road
        self.ground = ground
        self.static = static
        self.actors = actors
        self._ego_times = ego_times
        self._ego_s = ego_s

    def actor_poses(self, t: float) -> np.ndarray:
        """(A, 4, 4) world poses of all actors at time t."""
        if not self.actors:
            return np.zeros((0, 4, 4))
        ego_s = float(np.interp(t, self._ego_times, self._ego_s))
        s = np.array([ego_s + a.lead_gap if a.lead_gap is not None else a.s0 + a.speed * t for a in self.actors])
        d = np.array([a.d for a in self.actors])
        s = np.clip(s, 0.0, self.road.length)
        xy = self.road.to_world(s, d)
        _, heading, _ = self.road.frame_at(s)
        yaw = heading + np.where(np.array([a.speed for a in self.actors]) < 0, np.pi, 0.0)
        z = self.ground.height(xy)
        poses = np.tile(np.eye(4), (len(self.actors), 1, 1))
        c, sn = np.cos(yaw), np.sin(yaw)
        poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -sn, sn, c
        poses[:, :2, 3] = xy
        poses[:, 2, 3] = z
        return poses

    @property
    def actor_radii(self) -> np.ndarray:
        """(A,) horizontal radius of each actor's mesh about its origin."""
        return np.array([a.radius for a in self.actors])

    def posed_actors(self, poses: np.ndarray, which: np.ndarray) -> Mesh:
        """The actors selected by index array ``which``, placed at their ``poses``, as one mesh."""
        builder = MeshBuilder()
        for i in which:
            builder.add_mesh(self.actors[i].mesh.transformed(poses[i, :3, :3], poses[i, :3, 3]))
        return builder.build()


class _Layout:
    """Places objects in road coordinates into a MeshBuilder, enforcing clearance from the road."""

    def __init__(self, road: Road, ground: Ground, preset: Preset, rng: np.random.Generator,
                 s_range: tuple[float, float]):
        self.road, self.ground, self.preset, self.rng = road, ground, preset, rng
        self.s_lo, self.s_hi = s_range
        self.out = MeshBuilder()

    # -- helpers ---------------------------------------------------------------------------------
    def clear_of_road(self, s: float, d0: float, d1: float, length: float, min_abs_d: float) -> bool:
        """True when the footprint (s±length/2, d0..d1) keeps |d| >= min_abs_d from the whole road."""
        ss = s + np.array([-0.5, 0.0, 0.5]) * length
        dd = np.array([d0, 0.5 * (d0 + d1), d1])
        grid_s, grid_d = np.meshgrid(ss, dd, indexing="ij")
        world = self.road.to_world(grid_s.ravel(), grid_d.ravel())
        return bool(np.all(np.abs(self.road.project(world).d) >= min_abs_d - 1e-6))

    def roadside(self, s: float, d: float, margin: float = 0.3) -> bool:
        """True when road coordinates (s, d) lie off the carriageway of every stretch of road."""
        xy = self.road.to_world(np.array([s]), np.array([d]))
        return bool(abs(self.road.project(xy).d[0]) >= self.preset.road_half_width + margin)

    def place(self, s: float, d: float) -> tuple[np.ndarray, float, float]:
        """World xy, road heading and ground height at road coordinates (s, d)."""
        xy = self.road.to_world(np.array([s]), np.array([d]))[0]
        _, heading, _ = self.road.frame_at(np.array([s]))
        return xy, float(heading[0]), float(self.ground.height(xy[None])[0])

    def add_box(self, s: float, d: float, along: float, across: float, z0: float, z1: float,
                refl: float, label: int, passthrough: float = 0.0, yaw_offset: float = 0.0) -> None:
        xy, heading, _ = self.place(s, d)
        v, f = M.box(xy, heading + yaw_offset, along, across, z0, z1)
        self.out.add(v, f, refl, label, passthrough)

    def side_slots(self, spacing: float, jitter: float = 0.4) -> list[float]:
        """Positions along the road with a mean ``spacing`` (randomised)."""
        pos, s = [], self.s_lo + self.rng.uniform(0, spacing)
        while s < self.s_hi:
            pos.append(s)
            s += spacing * self.rng.uniform(1 - jitter, 1 + jitter)
        return pos

    # -- elements --------------------------------------------------------------------------------
    def tree(self, s: float, d: float, big: bool = True) -> None:
        rng = self.rng
        if not self.roadside(s, d):
            return
        xy, _, z = self.place(s, d)
        trunk_r = rng.uniform(0.12, 0.28) if big else rng.uniform(0.06, 0.12)
        base = rng.uniform(1.0, 2.4) if big else rng.uniform(0.5, 1.2)
        radii = np.array([rng.uniform(2.5, 4.5), 0.0, rng.uniform(2.0, 4.0)])
        if not big:
            radii *= 0.45
        radii[1] = radii[0] * rng.uniform(0.85, 1.15)
        v, f = M.cylinder(xy, trunk_r, z - 0.2, z + base + radii[2], sides=7,
                          tilt=rng.normal(0, 0.1, 2))
        self.out.add(v, f, rng.uniform(0.25, 0.45), M.VEGETATION)
        center = np.array([xy[0], xy[1], z + base + radii[2]])
        count = int(_CROWN_LEAVES_PER_M3 * 4.19 * np.prod(radii))
        v, f = M.leaf_cloud(rng, center, radii, count, _LEAF_SIZE)
        self.out.add(v, f, rng.uniform(0.25, 0.45, len(f)).astype(np.float32), M.VEGETATION)

    def bush(self, s: float, d: float) -> None:
        rng = self.rng
        if not self.roadside(s, d, margin=1.0):
            return
        xy, _, z = self.place(s, d)
        radii = np.array([rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.2), rng.uniform(0.3, 0.8)])
        count = int(_HEDGE_LEAVES_PER_M3 * 4.19 * np.prod(radii))
        v, f = M.leaf_cloud(rng, np.array([xy[0], xy[1], z + radii[2] * 0.8]), radii, count, _LEAF_SIZE * 0.7)
        self.out.add(v, f, rng.uniform(0.25, 0.45, len(f)).astype(np.float32), M.VEGETATION)

    def hedge(self, s0: float, s1: float, d: float) -> None:
        rng = self.rng
        height, thick = rng.uniform(0.8, 1.9), rng.uniform(0.6, 1.1)
        step = 3.0
        for s in np.arange(s0 + step / 2, s1, step):
            if not self.roadside(s, d, margin=1.0):
                continue
            xy, heading, z = self.place(s, d)
            radii = np.array([step * 0.6, thick / 2, height / 2])
            count = int(_HEDGE_LEAVES_PER_M3 * 4.19 * np.prod(radii))
            v, f = M.leaf_cloud(rng, np.zeros(3), radii, count, _LEAF_SIZE * 0.7)
            v = v @ M.yaw_matrix(heading).T + [xy[0], xy[1], z + height / 2]
            self.out.add(v, f, rng.uniform(0.25, 0.45, len(f)).astype(np.float32), M.VEGETATION)

    def fence(self, s0: float, s1: float, d: float) -> None:
        rng = self.rng
        if not (self.roadside(s0, d) and self.roadside(0.5 * (s0 + s1), d) and self.roadside(s1, d)):
            return
        _, _, z = self.place(0.5 * (s0 + s1), d)
        if rng.random() < 0.4:  # low garden wall in segments that follow the curve
            h, refl = rng.uniform(0.4, 1.1), rng.uniform(0.3, 0.5)
            for s in np.arange(s0, s1, 4.0):
                seg = min(4.0, s1 - s)
                _, _, zs = self.place(s + seg / 2, d)
                self.add_box(s + seg / 2, d, seg + 0.05, 0.25, zs - 0.3, zs + h, refl, M.FENCE)
            return
        h, refl = rng.uniform(1.0, 1.6), rng.uniform(0.2, 0.5)
        for s in np.arange(s0, s1 + 1e-6, 2.2):
            _, _, zs = self.place(s, d)
            self.add_box(s, d, 0.08, 0.08, zs - 0.2, zs + h, refl, M.FENCE)
        for s in np.arange(s0, s1, 4.0):
            seg = min(4.0, s1 - s)
            _, _, zs = self.place(s + seg / 2, d)
            for zr in (0.3, h - 0.15):
                self.add_box(s + seg / 2, d, seg, 0.04, zs + zr, zs + zr + 0.08, refl, M.FENCE)

    def pole(self, s: float, d: float, arm_side: float) -> None:
        rng = self.rng
        if d != 0.0 and not self.roadside(s, d, margin=0.2):  # d == 0: the median of a divided road
            return
        xy, heading, z = self.place(s, d)
        h = rng.uniform(5.5, 8.5)
        v, f = M.cylinder(xy, rng.uniform(0.08, 0.13), z - 0.2, z + h, sides=8)
        refl = rng.uniform(0.3, 0.6)
        self.out.add(v, f, refl, M.POLE)
        arm = rng.uniform(1.0, 2.2)
        self.add_box(s, d + arm_side * arm / 2, 0.1, arm, z + h - 0.15, z + h, refl, M.POLE)
        self.add_box(s, d + arm_side * arm, 0.3, 0.6, z + h - 0.35, z + h - 0.1, 0.5, M.POLE)

    def sign(self, s: float, d: float) -> None:
        if not self.roadside(s, d, margin=0.2):
            return
        xy, heading, z = self.place(s, d)
        v, f = M.cylinder(xy, 0.04, z - 0.2, z + 2.6, sides=6)
        self.out.add(v, f, 0.4, M.POLE)
        # The plate faces along the road; retro-reflective sheeting returns strongly.
        self.add_box(s, d, 0.03, 0.65, z + 2.0, z + 2.65, 0.9, M.POLE)

    def building(self, s0: float, s1: float, side: float, front: float, depth: float, height: float,
                 windows: bool) -> None:
        rng = self.rng
        length = s1 - s0
        s = 0.5 * (s0 + s1)
        zs = [self.place(s0 + f * length, side * (front + g * depth))[2] for f in (0, 1) for g in (0, 1)]
        base, top = min(zs) - 0.4, max(zs) + height
        refl = rng.uniform(0.18, 0.45)
        if not windows:
            self.add_box(s, side * (front + depth / 2), length, depth, base, top, refl, M.BUILDING)
            for _ in range(rng.integers(0, 3)):  # bays and porches break up plain facades
                w = rng.uniform(1.5, min(5.0, length * 0.4))
                at = rng.uniform(s0 + w / 2, s1 - w / 2)
                proj = rng.uniform(0.4, 1.4)
                self.add_box(at, side * (front - proj / 2), w, proj, base, base + 0.4 + rng.uniform(2.5, 6.0),
                             refl, M.BUILDING)
            return
        # A hollow street front: wall piers and floor bands around window openings, glass in the
        # openings, rooms behind (the core's front wall 2-3.5 m back) and closed ends.
        room = rng.uniform(2.0, 3.5)
        wall = 0.3
        self.add_box(s, side * (front + room + (depth - room) / 2), length, depth - room, base, top, refl,
                     M.BUILDING)
        floors = max(1, int(height // 3.0))
        fh = (top - base - 0.4) / floors
        bays = max(1, int(round(length / rng.uniform(2.6, 4.2))))
        bay = length / bays
        win_w = bay * rng.uniform(0.4, 0.65)
        sill, win_h = fh * rng.uniform(0.28, 0.38), fh * rng.uniform(0.4, 0.55)
        d_wall = side * (front + wall / 2)
        for k in range(bays + 1):
            w = (bay - win_w) / (1 if 0 < k < bays else 2)
            at = s0 + k * bay + (w / 2 if k == 0 else -w / 2 if k == bays else 0.0)
            self.add_box(at, d_wall, w, wall, base, top, refl, M.BUILDING)
        level = base + 0.4
        bands = [(base, level + sill)]
        for fl in range(floors):
            lo = level + fl * fh + sill + win_h
            hi = level + (fl + 1) * fh + (sill if fl + 1 < floors else 0.0)
            bands.append((lo, min(hi, top)))
        for lo, hi in bands:
            if hi > lo:
                self.add_box(s, d_wall, length, wall, lo, hi, refl, M.BUILDING)
        self.add_box(s, side * (front + wall / 2), length, 0.02, base, top, 0.08, M.GLASS, passthrough=0.75)
        for end in (s0 + 0.15, s1 - 0.15):
            self.add_box(end, side * (front + room / 2), 0.3, room, base, top, refl, M.BUILDING)

    def simple_block(self, s0: float, s1: float, side: float, front: float, depth: float, height: float) -> None:
        length = s1 - s0
        s = 0.5 * (s0 + s1)
        _, _, z = self.place(s, side * (front + depth / 2))
        self.add_box(s, side * (front + depth / 2), length, depth, z - 1.0, z + height, self.rng.uniform(0.15, 0.4),
                     M.BUILDING)


def _streetscape(lay: _Layout, side: float) -> None:
    """Lots, buildings, yards, fences and trees on one side of the road."""
    p, rng, g = lay.preset, lay.rng, lay.ground
    line = float(g.building_line(np.array([side]))[0])
    s = lay.s_lo
    while s < lay.s_hi:
        width = rng.uniform(*p.frontage)
        s0, s1 = s, s + width
        s = s1 + (rng.uniform(*p.gap) if rng.random() < 0.6 else rng.uniform(0.2, 1.0))
        if rng.random() > p.building_prob:
            if p.bush_density > 0:
                for _ in range(rng.poisson(p.bush_density * width * 3)):
                    lay.bush(rng.uniform(s0, s1), side * (line + rng.uniform(0.5, 8.0)))
            continue
        setback = rng.uniform(*p.setback)
        depth, height = rng.uniform(*p.depth), rng.uniform(*p.height)
        front = line + setback
        if not lay.clear_of_road(0.5 * (s0 + s1), side * front, side * (front + depth), width, line):
            continue
        lay.building(s0, s1, side, front, depth, height, rng.random() < p.window_prob)
        if setback > 1.5:
            lot = side * (line + 0.4)
            r = rng.random()
            if r < p.hedge_prob:
                lay.hedge(s0, s1, lot)
            elif r < p.hedge_prob + p.fence_prob:
                lay.fence(s0, s1, lot)
            if setback > 2.5:
                for _ in range(rng.poisson(p.yard_trees)):
                    lay.tree(rng.uniform(s0, s1), side * (line + setback * rng.uniform(0.3, 0.7)),
                             big=rng.random() < 0.7)
            for _ in range(rng.poisson(p.bush_density * width)):
                lay.bush(rng.uniform(s0, s1), side * (line + rng.uniform(0.8, max(1.0, setback - 0.8))))
    if p.back_row:
        s = lay.s_lo
        while s < lay.s_hi:
            width = rng.uniform(8, 25)
            front = line + rng.uniform(18, 28)
            depth = rng.uniform(8, 15)
            if lay.clear_of_road(s + width / 2, side * front, side * (front + depth), width, line + 12):
                if rng.random() < 0.85:
                    lay.simple_block(s, s + width, side, front, depth, rng.uniform(6, 20))
                else:
                    lay.tree(s + width / 2, side * (front + 2))
            s += width + rng.uniform(0.5, 4)
    if p.tree_spacing > 0:
        for st in lay.side_slots(p.tree_spacing):
            if rng.random() < 0.85:
                lay.tree(st, side * (p.road_half_width + rng.uniform(0.6, max(0.8, line - p.road_half_width - 0.6))))


def _furniture(lay: _Layout) -> None:
    """Poles, signs, walls, rails and tunnels: the long and the regular structures."""
    p, rng = lay.preset, lay.rng
    edge = p.road_half_width
    if p.pole_spacing > 0:
        for i, s in enumerate(lay.side_slots(p.pole_spacing, 0.15)):
            if p.median_barrier:
                lay.pole(s, 0.0, arm_side=1.0 if i % 2 else -1.0)
            else:
                side = 1.0 if i % 2 else -1.0
                lay.pole(s, side * (edge + 0.45), arm_side=-side)
            if rng.random() < p.sign_prob:
                side = rng.choice([-1.0, 1.0])
                lay.sign(s + rng.uniform(3, 10), side * (edge + rng.uniform(0.3, 1.0)))
    if p.median_barrier:
        for s in np.arange(lay.s_lo, lay.s_hi, 4.0):
            _, _, z = lay.place(s + 2, 0.0)
            lay.add_box(s + 2, 0.0, 4.05, 0.55, z - 0.2, z + 0.82, 0.35, M.FENCE)
    if p.guard_rails:
        for side in (-1.0, 1.0):
            d = side * (edge + 0.5)
            for s in np.arange(lay.s_lo, lay.s_hi, 2.0):
                _, _, z = lay.place(s, d)
                lay.add_box(s, d, 0.12, 0.1, z - 0.2, z + 0.75, 0.3, M.FENCE)
                lay.add_box(s + 1.0, d - side * 0.08, 2.05, 0.05, z + 0.45, z + 0.78, 0.45, M.FENCE)
    if p.noise_wall_prob > 0:
        for side in (-1.0, 1.0):
            s = lay.s_lo
            while s < lay.s_hi:
                length = rng.uniform(60, 300)
                if rng.random() < p.noise_wall_prob:
                    d = side * (lay.ground.building_line(np.array([side]))[0] + rng.uniform(1.0, 3.0))
                    h = rng.uniform(3.0, 5.0)
                    for ss in np.arange(s, min(s + length, lay.s_hi), 4.0):
                        _, _, z = lay.place(ss + 2, d)
                        lay.add_box(ss + 2, d, 4.05, 0.3, z - 0.5, z + h, 0.3, M.FENCE)
                s += length + rng.uniform(50, 400)
    if p.gantry_spacing > 0:
        for s in lay.side_slots(p.gantry_spacing, 0.3):
            _, _, z = lay.place(s, 0.0)
            for side in (-1.0, 1.0):
                lay.add_box(s, side * (edge + 1.5), 0.4, 0.4, z - 0.3, z + 7.0, 0.4, M.POLE)
            lay.add_box(s, 0.0, 0.6, 2 * edge + 3.0, z + 6.3, z + 7.0, 0.4, M.POLE)
            lay.add_box(s, -edge * 0.5, 0.05, edge * 0.8, z + 5.0, z + 6.3, 0.9, M.POLE)
    if p.walls > 0:
        _corridor(lay)


def _corridor(lay: _Layout) -> None:
    """Continuous walls at the back of the sidewalks, a tunnel roof over part of the road, rare niches."""
    p, rng = lay.preset, lay.rng
    total = lay.s_hi - lay.s_lo
    tunnel_len = p.tunnel_fraction * total
    t0 = lay.s_lo + rng.uniform(0, max(total - tunnel_len, 1e-6))
    slots = np.round(np.asarray(lay.side_slots(p.niche_spacing, 0.4)) / 4.0).astype(int) \
        if p.niche_spacing > 0 else np.zeros(0, int)
    niches_side = {int(k): float(rng.choice([-1.0, 1.0])) for k in slots}
    niches = set(niches_side)
    for s in np.arange(lay.s_lo, lay.s_hi, 4.0):
        mid = s + 2.0
        in_tunnel = t0 <= mid <= t0 + tunnel_len
        top = p.tunnel_height if in_tunnel else p.walls
        for side in (-1.0, 1.0):
            line = float(lay.ground.building_line(np.array([side]))[0])
            _, _, z = lay.place(mid, side * line)
            lay.add_box(mid, side * (line + 0.3), 4.05, 0.6, z - 0.5, z + top + 0.3, 0.35, M.BUILDING)
            if int(round(s / 4.0)) in niches and side == niches_side[int(round(s / 4.0))]:
                lay.add_box(mid, side * (line - 0.25), 1.2, 0.5, z, z + 2.5, 0.4, M.BUILDING)
        if in_tunnel:
            _, _, z = lay.place(mid, 0.0)
            span = 2 * (p.road_half_width + max(p.sidewalk)) + 1.2
            lay.add_box(mid, 0.0, 4.05, span, z + p.tunnel_height, z + p.tunnel_height + 0.4, 0.3, M.BUILDING)


def _parked_cars(lay: _Layout, car_models: list[tuple[np.ndarray, np.ndarray, float]]) -> None:
    p, rng = lay.preset, lay.rng
    if p.parked_prob <= 0:
        return
    for side in (-1.0, 1.0):
        d = side * (p.road_half_width - p.parked_offset)
        s = lay.s_lo + rng.uniform(0, 5)
        while s < lay.s_hi:
            verts, faces, length = car_models[rng.integers(len(car_models))]
            slot = length + rng.uniform(0.7, 2.5)
            if rng.random() < p.parked_prob and lay.clear_of_road(s + slot / 2, d - 0.9, d + 0.9, length,
                                                                     p.road_half_width - 2.3):
                xy, heading, z = lay.place(s + slot / 2, d + rng.normal(0, 0.12))
                yaw = heading + (np.pi if side > 0 else 0.0) + rng.normal(0, 0.03)
                v = verts @ M.yaw_matrix(yaw).T + [xy[0], xy[1], z]
                refl = np.full(len(faces), rng.uniform(0.06, 0.4), np.float32)
                lay.out.add(v, faces, refl, M.VEHICLE)
            s += slot


def _actors(lay: _Layout, car_models: list, ego_speed: float) -> list[Actor]:
    p, rng = lay.preset, lay.rng
    actors: list[Actor] = []

    def mesh_of(model: tuple[np.ndarray, np.ndarray, float]) -> Mesh:
        verts, faces, _ = model
        n = len(faces)
        return Mesh(verts, faces, np.full(n, rng.uniform(0.06, 0.4), np.float32), np.zeros(n, np.float32),
                    np.full(n, M.VEHICLE, np.uint8))

    def lane(d: float, direction: float, per_100m: float) -> None:
        """Cars in one lane share the lane's speed (no overtaking inside a lane), >= 12 m apart."""
        speed = direction * float(rng.uniform(*p.traffic_speed))
        pos = lay.s_lo + rng.exponential(100.0 / per_100m)
        while pos < lay.s_hi:
            actors.append(Actor(mesh_of(car_models[rng.integers(len(car_models))]), d, float(pos), speed))
            pos += 12.0 + rng.exponential(100.0 / per_100m)

    # Oncoming traffic left of the centreline (three lanes on multi-lane roads), same-direction
    # traffic in the ego's neighbouring lanes.
    multi = p.same_direction_per_100m > 0
    if p.oncoming_per_100m > 0:
        for d in ([p.oncoming_offset - 3.5, p.oncoming_offset, p.oncoming_offset + 3.5] if multi
                  else [p.oncoming_offset]):
            lane(d, -1.0, p.oncoming_per_100m / (3 if multi else 1))
    if multi:
        for d in (-p.lane_offset + 3.5, -p.lane_offset - 3.5):
            lane(d, 1.0, p.same_direction_per_100m / 2)
    if rng.random() < p.lead_car_prob:
        gap = float(rng.uniform(12.0, 25.0) + 0.8 * ego_speed)
        actors.append(Actor(mesh_of(car_models[rng.integers(len(car_models))]), -p.lane_offset, 0.0, 0.0,
                            lead_gap=gap))
    return actors


def build_scene(road: Road, preset: Preset, rng: np.random.Generator, ego_times: np.ndarray,
                ego_s: np.ndarray) -> Scene:
    """The whole scene for a sequence: ground, static objects over the road's length, actors."""
    ground = Ground(road, preset, rng)
    lay = _Layout(road, ground, preset, rng, (0.0, road.length))
    car_models = [M.car(rng) for _ in range(8)]
    for side in (-1.0, 1.0):
        _streetscape(lay, side)
    _furniture(lay)
    _parked_cars(lay, car_models)
    mean_speed = float((ego_s[-1] - ego_s[0]) / max(ego_times[-1] - ego_times[0], 1e-6))
    actors = _actors(lay, car_models, mean_speed)
    lay.out.add_mesh(ground.mesh(rng))
    return Scene(road, ground, lay.out.build(), actors, ego_times, ego_s)
