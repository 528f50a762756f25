"""Physics of a drop sequence: pybullet (DIRECT mode) drops parts into a bin in batches and lets them settle.

Bin -> static boxes (thick floor, thick walls; a concave bin floor lets thin parts tunnel). Workpiece ->
dynamic body whose collision shape is its convex pieces. Out: (4, 4) float64 T_world_from_part per part.
"""

from __future__ import annotations

import logging

import numpy as np

from binseg.simulation.bins import Bin
from binseg.simulation.workpieces import Workpiece

log = logging.getLogger(__name__)

#: Physics time step, seconds (Bullet's default; larger steps let 1.5 mm plates pass through each other).
TIME_STEP = 1.0 / 240.0
#: A batch has settled when no part moves faster than this, metres per second.
SETTLE_SPEED = 0.05
#: Steps between two settle checks, and the most steps one batch may take (2.5 s of simulated time).
CHECK_EVERY = 20
MAX_SETTLE_STEPS = 600
#: Contact error reduction: pybullet's default leaves a resting part 1-2 mm inside the floor, which matters
#: for 1.5 mm sheet metal; 0.8 corrects penetration within a few steps.
CONTACT_ERP = 0.8
#: Collision margin of the parts' convex hulls, metres. Bullet's default (about 1 mm) pads every hull, so
#: a plate would float 1 mm above the floor; the margin is added outside the hull.
PART_MARGIN = 0.0002
#: Parts released together; they start on non-overlapping spots above the pile.
BATCH_SIZE = 10


def _import_pybullet():
    try:
        import pybullet
    except ImportError as error:  # pragma: no cover - pybullet is pinned in requirements
        raise ImportError("simulation needs pybullet: pip install binseg[sim]") from error
    return pybullet


class DropPhysics:
    """One pybullet world holding one bin; parts are added batch by batch.

    Use as a context manager so the pybullet client is always closed. The world is deterministic:
    the same bin, parts and rng give the same poses (one client per scene, no threads).
    """

    def __init__(self, bin: Bin, *, time_step: float = TIME_STEP, solver_iterations: int = 10,
                 freeze_settled: bool = False):
        p = _import_pybullet()
        self._p = p
        self.bin = bin
        self.client = p.connect(p.DIRECT)
        p.resetSimulation(physicsClientId=self.client)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setPhysicsEngineParameter(fixedTimeStep=time_step, numSolverIterations=solver_iterations,
                                    deterministicOverlappingPairs=1, erp=CONTACT_ERP, contactERP=CONTACT_ERP,
                                    frictionERP=0.2, physicsClientId=self.client)
        self._add_bin()
        self.bodies: list[int] = []
        self.parts: list[Workpiece] = []
        self._shapes: dict[int, int] = {}
        self.num_steps = 0
        # Freezing: once a batch has settled, its parts become static before the next batch falls on them.
        # Each step then costs what one batch costs instead of growing with the pile (measured: 13 ms a step
        # at 58 parts). The pile no longer shifts under new parts, a small loss of realism; the poses stay
        # what physics produced, so labels stay exact.
        self.freeze_settled = freeze_settled
        self._frozen: set[int] = set()

    def __enter__(self) -> "DropPhysics":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.client is not None:
            self._p.disconnect(physicsClientId=self.client)
            self.client = None

    def _add_bin(self) -> None:
        p, c = self._p, self.client
        for centre, half in self.bin.collision_boxes:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=c)
            p.createMultiBody(0, shape, basePosition=list(centre), physicsClientId=c)
        for points in self.bin.collision_hulls:
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=np.asarray(points).tolist(), physicsClientId=c)
            p.createMultiBody(0, shape, physicsClientId=c)
        if self.bin.collision_mesh is not None:
            vertices, faces = self.bin.collision_mesh
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=vertices.tolist(), indices=faces.ravel().tolist(),
                                           flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=c)
            p.createMultiBody(0, shape, physicsClientId=c)

    def _shapes_of(self, part: Workpiece) -> list[int]:
        """Collision shape ids of the part's convex pieces (created once per Workpiece object)."""
        p, c = self._p, self.client
        key = id(part)
        if key not in self._shapes:
            self._shapes[key] = [p.createCollisionShape(p.GEOM_MESH, vertices=np.asarray(v).tolist(), physicsClientId=c)
                                 for v in part.convex_pieces]
        return self._shapes[key]

    def _create_body(self, part: Workpiece, position: np.ndarray, quaternion: np.ndarray, mass: float | None = None) -> int:
        """A dynamic body: the first convex piece is the base, the others are links on fixed joints
        (pybullet's createCollisionShapeArray takes no vertex lists, so a compound of hulls needs links)."""
        p, c = self._p, self.client
        shapes = self._shapes_of(part)
        share = (part.mass if mass is None else mass) / len(shapes)
        others = shapes[1:]
        return p.createMultiBody(
            share, shapes[0], basePosition=position.tolist(), baseOrientation=quaternion.tolist(),
            linkMasses=[share] * len(others), linkCollisionShapeIndices=others,
            linkVisualShapeIndices=[-1] * len(others), linkPositions=[[0, 0, 0]] * len(others),
            linkOrientations=[[0, 0, 0, 1]] * len(others), linkInertialFramePositions=[[0, 0, 0]] * len(others),
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * len(others), linkParentIndices=[0] * len(others),
            linkJointTypes=[p.JOINT_FIXED] * len(others), linkJointAxis=[[0, 0, 1]] * len(others),
            physicsClientId=c)

    def pile_top(self) -> float:
        """Highest point of any part (or the floor, 0), metres."""
        top = 0.0
        for body in self.bodies:
            top = max(top, self._p.getAABB(body, physicsClientId=self.client)[1][2])
        return top

    def _spawn_spots(self, parts: list[Workpiece], rng: np.random.Generator) -> np.ndarray:
        """(len(parts), 3) start positions above the pile: inside the bin footprint, no two overlapping."""
        half_x, half_y = self.bin.inner_size[0] / 2, self.bin.inner_size[1] / 2
        base = max(self.pile_top(), 0.0) + 0.02
        spots = []
        for part in parts:
            radius = part.radius
            room_x, room_y = max(half_x - radius, 0.0), max(half_y - radius, 0.0)
            z = base + radius
            for _ in range(30):
                xy = rng.uniform([-room_x, -room_y], [room_x, room_y])
                clear = all(np.linalg.norm(xy - s[:2]) > radius + r or abs(z - s[2]) > radius + r
                            for s, r in spots)
                if clear:
                    break
            else:  # no free spot at this height: stack above the others
                z = max(s[2] + r for s, r in spots) + radius
            spots.append((np.array([xy[0], xy[1], z]), radius))
        return np.array([s for s, _ in spots])

    def drop(self, parts: list[Workpiece], rng: np.random.Generator) -> None:
        """Release parts (random orientation, random spot over the bin) and settle them, batch by batch."""
        p, c = self._p, self.client
        for start in range(0, len(parts), BATCH_SIZE):
            batch = parts[start:start + BATCH_SIZE]
            if self.freeze_settled:
                self._freeze()
            spots = self._spawn_spots(batch, rng)
            for part, spot in zip(batch, spots):
                quaternion = rng.standard_normal(4)
                quaternion /= np.linalg.norm(quaternion)
                body = self._create_body(part, spot, quaternion)
                for link in range(-1, p.getNumJoints(body, physicsClientId=c)):
                    p.changeDynamics(body, link, lateralFriction=0.5, restitution=0.05, linearDamping=0.04,
                                     angularDamping=0.1, collisionMargin=PART_MARGIN, physicsClientId=c)
                self.bodies.append(body)
                self.parts.append(part)
            self.settle()
        self._remove_escaped()

    def _freeze(self) -> None:
        """Replace every part dropped so far by a static copy at the same pose, so only the next batch is
        simulated. A copy, not mass 0: Bullet keeps computing contacts between bodies whose mass was set to
        0 afterwards, but skips static-static pairs of bodies created static."""
        p, c = self._p, self.client
        for index, body in enumerate(self.bodies):
            if body in self._frozen:
                continue
            position, quaternion = p.getBasePositionAndOrientation(body, physicsClientId=c)
            p.removeBody(body, physicsClientId=c)
            frozen = self._create_body(self.parts[index], np.asarray(position), np.asarray(quaternion), mass=0.0)
            for link in range(-1, p.getNumJoints(frozen, physicsClientId=c)):
                p.changeDynamics(frozen, link, lateralFriction=0.5, restitution=0.05, collisionMargin=PART_MARGIN,
                                 physicsClientId=c)
            self.bodies[index] = frozen
            self._frozen.add(frozen)

    def settle(self, max_steps: int = MAX_SETTLE_STEPS) -> bool:
        """Step until every part is slower than SETTLE_SPEED (True) or max_steps pass (False)."""
        p, c = self._p, self.client
        for done in range(0, max_steps, CHECK_EVERY):
            for _ in range(CHECK_EVERY):
                p.stepSimulation(physicsClientId=c)
            self.num_steps += CHECK_EVERY
            if self.max_speed() < SETTLE_SPEED:
                return True
        return False

    def max_speed(self) -> float:
        """Largest linear speed of any part, metres per second (angular speed times radius counts too)."""
        speed = 0.0
        for body, part in zip(self.bodies, self.parts):
            if body in self._frozen:
                continue
            linear, angular = self._p.getBaseVelocity(body, physicsClientId=self.client)
            speed = max(speed, float(np.linalg.norm(linear)), float(np.linalg.norm(angular)) * part.radius)
        return speed

    def _remove_escaped(self) -> None:
        """Drop parts that bounced out of the bin or fell through: the bin interior is the only place allowed."""
        half_x, half_y = self.bin.interior_half_xy
        keep_bodies, keep_parts = [], []
        for body, part, pose in zip(self.bodies, self.parts, self.poses()):
            x, y, z = pose[:3, 3]
            inside = abs(x) <= half_x and abs(y) <= half_y and -0.005 <= z <= self.bin.rim_z + part.radius
            if inside:
                keep_bodies.append(body)
                keep_parts.append(part)
            else:
                log.debug("removed a part that left the bin at (%.3f, %.3f, %.3f)", x, y, z)
                self._p.removeBody(body, physicsClientId=self.client)
        self.bodies, self.parts = keep_bodies, keep_parts

    def poses(self) -> list[np.ndarray]:
        """(4, 4) float64 T_world_from_part of every part now in the bin, in drop order."""
        poses = []
        for body in self.bodies:
            position, quaternion = self._p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            pose = np.eye(4)
            pose[:3, :3] = np.asarray(self._p.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
            pose[:3, 3] = position
            poses.append(pose)
        return poses
