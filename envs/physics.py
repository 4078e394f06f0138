"""Many copies of a 2D robot arena in ONE pymunk space, stepped with numpy batches.

Every environment copy is placed at its own offset, far enough from the others that
no shape of one copy ever touches a shape of another, so a single
:class:`pymunk.Space` simulates all copies at once and the state moves in and out
through :mod:`pymunk.batch` (one C loop per direction, no per-body Python).

Robots are dynamic circles with infinite moment (they never spin) and no friction
(they slide along walls). They are driven by a deadbeat velocity controller: each
substep applies the force ``m * gain * (v_cmd - v) / dt_sub``. Chipmunk integrates
forces into velocities *after* finding contacts and *before* the impulse solver, so
the commanded velocity is corrected by the contacts before it moves the body; setting
velocities directly would instead move robots through walls, because Chipmunk
integrates positions first. The same order means a command changes the velocity in
its own step and the position from the next step on: the robot state is
``(position, velocity)``, both observed. Walls and gates are static segments on the space's
static body; a gate opens by turning its segment into a sensor.

Contacts exist only once shapes overlap, so in one substep a robot can sink into a
wall by its travel ``v * dt_sub`` and two robots into each other by twice that; the
configs keep the travel below half a robot radius (raise ``substeps`` for faster
robots), so robots never pass through walls or each other.

Pymunk traps this module avoids (seen in an earlier prototype):

* ``collision_slop`` defaults to 0.1 (pixel units); metres need ~0.002;
* unequal substeps make bodies jump, so the substeps are equal;
* :func:`pymunk.batch.set_space_bodies` reads one record per body in the space,
  including the static body once a static shape was added: the force buffer carries
  one trailing zero record for it (a short buffer reads past its end).
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pymunk.batch as pb

__all__ = ["PhysicsBatch"]


class PhysicsBatch:
    """``n_envs`` copies of one arena of walls and gates with ``n_agents`` robots each.

    Args:
        n_envs: number of environment copies.
        n_agents: robots per copy.
        radius: robot radius in metres.
        walls: ``(n_walls, 4)`` segments ``x0, y0, x1, y1`` in the local frame.
        gates: ``(n_gates, 4)`` segments that can be opened per copy.
        arena: ``(width, height)`` of one copy in metres (sets the copy spacing).
        dt: duration of one environment step in seconds.
        substeps: equal physics substeps per environment step.
        wall_radius: half thickness of wall segments in metres.
        collision_slop: allowed overlap before the solver pushes apart, metres.
        iterations: impulse solver iterations per substep.
        velocity_gain: fraction of the velocity error the controller removes per
            substep (1 = deadbeat).

    Attributes ``pos`` and ``vel`` are ``(n_envs, n_agents, 2)`` float64 arrays in
    each copy's local frame, refreshed by :meth:`step` and :meth:`set_state`.
    """

    def __init__(
        self,
        n_envs: int,
        n_agents: int,
        *,
        radius: float,
        walls: np.ndarray,
        gates: np.ndarray,
        arena: tuple[float, float],
        dt: float,
        substeps: int = 1,
        wall_radius: float = 0.02,
        collision_slop: float = 0.002,
        iterations: int = 4,
        velocity_gain: float = 1.0,
    ) -> None:
        self.n_envs = int(n_envs)
        self.n_agents = int(n_agents)
        self.radius = float(radius)
        self.walls = np.asarray(walls, dtype=np.float64).reshape(-1, 4)
        self.gates = np.asarray(gates, dtype=np.float64).reshape(-1, 4)
        self.dt_sub = float(dt) / int(substeps)
        self.substeps = int(substeps)
        self.wall_radius = float(wall_radius)
        self.collision_slop = float(collision_slop)
        self.iterations = int(iterations)
        self.velocity_gain = float(velocity_gain)
        spacing = max(arena) + 4.0 + 4.0 * self.radius
        columns = max(1, math.ceil(math.sqrt(self.n_envs)))
        index = np.arange(self.n_envs)
        #: ``(n_envs, 2)`` world-frame origin of each copy.
        self.offsets = np.stack([index % columns, index // columns], axis=1) * spacing
        # Per-robot copy of the offsets, so reading the state subtracts without the
        # (slow, size-2 innermost) broadcast.
        self._robot_offsets = np.repeat(self.offsets, self.n_agents, axis=0)
        self.pos = np.zeros((self.n_envs, self.n_agents, 2))
        self.vel = np.zeros((self.n_envs, self.n_agents, 2))
        # The same arrays as complex x + iy, one element per robot: a complex subtraction
        # or copy is the two float ones bit for bit, in one numpy inner loop.
        n = self.n_envs * self.n_agents
        self._robot_offsets_c = self._robot_offsets.view(np.complex128).reshape(n)
        self._pos_c = self.pos.view(np.complex128).reshape(n)
        self._vel_c = self.vel.view(np.complex128).reshape(n)
        self.rebuild()

    def rebuild(self) -> None:
        """Recreate the space from scratch (robots at rest at their copy's origin).

        A seeded reset calls this so no contact cache survives from an earlier
        episode: the same seed then gives the same trajectory bit for bit.
        """
        space = pymunk.Space()
        # A spatial hash instead of Chipmunk's default bounding-box tree: every shape of
        # the batch is a robot-sized circle or a wall of a few metres, the case a hash
        # serves best, and it made the batched step 1.4-1.6x faster at 4 and 12 robots
        # (bench/envs.py). Cells of 20 robot radii (2 m at the default 0.1 m).
        n_shapes = self.n_envs * (len(self.walls) + len(self.gates) + self.n_agents)
        space.use_spatial_hash(20.0 * self.radius, max(1000, 2 * n_shapes))
        space.collision_slop = self.collision_slop
        space.iterations = self.iterations
        space.damping = 1.0
        static = space.static_body
        self._gate_shapes: list[list[pymunk.Segment]] = []
        for e in range(self.n_envs):
            ox, oy = self.offsets[e]
            for x0, y0, x1, y1 in self.walls:
                shape = pymunk.Segment(
                    static, (x0 + ox, y0 + oy), (x1 + ox, y1 + oy), self.wall_radius
                )
                shape.friction = 0.0
                shape.elasticity = 0.0
                space.add(shape)
            gates = []
            for x0, y0, x1, y1 in self.gates:
                shape = pymunk.Segment(
                    static, (x0 + ox, y0 + oy), (x1 + ox, y1 + oy), self.wall_radius
                )
                shape.friction = 0.0
                shape.elasticity = 0.0
                space.add(shape)
                gates.append(shape)
            self._gate_shapes.append(gates)
        self.gate_open = np.zeros((self.n_envs, len(self.gates)), dtype=bool)
        bodies = []
        for e in range(self.n_envs):
            for r in range(self.n_agents):
                body = pymunk.Body(1.0, math.inf)
                body.position = tuple(self.offsets[e] + (r + 1) * 2.5 * self.radius)
                circle = pymunk.Circle(body, self.radius)
                circle.friction = 0.0
                circle.elasticity = 0.0
                space.add(body, circle)
                bodies.append(body)
        self.space = space
        self._bodies = bodies
        n_bodies = len(bodies)
        # Records come in the space's native body order: the robots first, then the
        # static body (once it has shapes). Check it rather than trust it.
        probe = pb.Buffer()
        pb.get_space_bodies(space, pb.BodyFields.BODY_ID, probe)
        ids = np.frombuffer(probe.int_buf(), dtype=np.uintp)
        expected = np.array([b.id for b in bodies], dtype=np.uintp)
        if not np.array_equal(ids[:n_bodies], expected):
            raise RuntimeError("pymunk body iteration order differs from insertion order")
        self._n_records = len(ids)
        self._state_fields = pb.BodyFields.POSITION | pb.BodyFields.VELOCITY
        layout = pb.get_body_layout(self._state_fields)
        self._pos_at = layout[pb.BodyFields.POSITION][0]
        self._vel_at = layout[pb.BodyFields.VELOCITY][0]
        self._stride = layout.float_stride
        if self._pos_at % 2 or self._vel_at % 2 or self._stride % 2:
            raise RuntimeError("pymunk body records do not hold x, y pairs at even offsets")
        self._get_buffer = pb.Buffer()
        self._force = np.zeros((self._n_records, 2))
        self._force_buffer = pb.Buffer()
        self._force_buffer.set_float_buf(self._force)
        self._state = np.zeros((self._n_records, self._stride))
        self._state_buffer = pb.Buffer()
        self._state_buffer.set_float_buf(self._state)
        self._read_state()

    def step(self, velocity_command: np.ndarray) -> None:
        """Advance every copy by one environment step.

        Args:
            velocity_command: ``(n_envs, n_agents, 2)`` commanded velocities, m/s.
        """
        n = self.n_envs * self.n_agents
        command = velocity_command.reshape(n, 2)
        scale = self.velocity_gain / self.dt_sub  # unit mass
        force = self._force[:n]
        velocity = self.vel.reshape(n, 2)
        for sub in range(self.substeps):
            if sub:
                velocity = self._read_velocity()
            np.subtract(command, velocity, out=force)
            force *= scale
            pb.set_space_bodies(self.space, pb.BodyFields.FORCE, self._force_buffer)
            self.space.step(self.dt_sub)
        self._read_state()

    def set_state(
        self, env_ids: np.ndarray, pos: np.ndarray, vel: np.ndarray | None = None
    ) -> None:
        """Teleport the robots of some copies.

        Args:
            env_ids: ``(k,)`` copy indices.
            pos: ``(k, n_agents, 2)`` local positions.
            vel: ``(k, n_agents, 2)`` velocities (zero when omitted).
        """
        self.pos[env_ids] = pos
        self.vel[env_ids] = 0.0 if vel is None else vel
        n = self.n_envs * self.n_agents
        world = self.pos.reshape(n, 2) + self._robot_offsets
        self._state[:n, self._pos_at : self._pos_at + 2] = world
        self._state[:n, self._vel_at : self._vel_at + 2] = self.vel.reshape(n, 2)
        # The trailing record is the static body's: it stays at rest at the origin.
        self._state[n:] = 0.0
        pb.set_space_bodies(self.space, self._state_fields, self._state_buffer)

    def set_gates(self, open_mask: np.ndarray) -> None:
        """Open (True) or close (False) gates: ``open_mask`` is ``(n_envs, n_gates)``."""
        changed = open_mask != self.gate_open
        if not changed.any():  # the common case: one cheap check per step
            return
        for e, g in np.argwhere(changed):
            self._gate_shapes[e][g].sensor = bool(open_mask[e, g])
        self.gate_open[...] = open_mask

    def _read_velocity(self) -> np.ndarray:
        self._get_buffer.clear()
        pb.get_space_bodies(self.space, pb.BodyFields.VELOCITY, self._get_buffer)
        n = self.n_envs * self.n_agents
        return np.frombuffer(self._get_buffer.float_buf(), dtype=np.float64).reshape(-1, 2)[:n]

    def _read_state(self) -> None:
        self._get_buffer.clear()
        pb.get_space_bodies(self.space, self._state_fields, self._get_buffer)
        n = self.n_envs * self.n_agents
        records = np.frombuffer(self._get_buffer.float_buf(), dtype=np.complex128)
        records = records.reshape(-1, self._stride // 2)[:n]
        np.subtract(records[:, self._pos_at // 2], self._robot_offsets_c, out=self._pos_c)
        np.copyto(self._vel_c, records[:, self._vel_at // 2])
