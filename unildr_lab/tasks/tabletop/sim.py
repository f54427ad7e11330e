"""A small kinematic tabletop simulator (no physics engine): gripper motion, grasping,
releasing with stacking, and pushing.

Action (7,) = ``(dx, dy, dz, droll, dpitch, dyaw, grip)``:

- ``dx, dy, dz`` move the grasp point; each is clipped to ``[-max_step, max_step]``;
- ``droll, dpitch`` are accepted (the usual 7-D end-effector action) and **ignored**:
  the gripper always points straight down;
- ``dyaw`` turns the gripper about the vertical, clipped to ``[-max_yaw_step, max_yaw_step]``;
- ``grip > 0.5`` means "open", ``grip <= 0.5`` means "closed".

One :meth:`TabletopEnv.step` does, in order:

1. **move** the gripper (the grasp point stays in ``[0,1]^2 x [Z_MIN, Z_MAX]``); a held
   block moves rigidly with it and is kept above the table and inside it;
2. **push**: with no block held, a block whose height band contains the grasp point is
   pushed horizontally when the fingers (a disk of radius GRIPPER_RADIUS) move into its
   side from outside (or were already touching it): it slides along the motion just far
   enough to stay in contact; a pushed block pushes the blocks ahead of it the same way.
   Fingers that are already inside a block's footprint (an open gripper that descended
   around it to grasp) never push it, and vertical motion never pushes. The table edge
   stops pushed blocks, and the fingers with them;
3. **grip**: closing (open -> closed) with the grasp point within GRASP_RADIUS of a
   block centre horizontally and inside its height band grasps it (only a block with
   nothing on top); opening releases the held block;
4. **settle**: every block not held drops onto the highest surface below its footprint
   (table, pad, or the top of another block: that is how stacks form).

Simplifications, on purpose: a held block passes through other blocks; the gripper
body above the fingers collides with nothing; yaw does not matter for grasping (cubes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .families import WORDS, instruction, sample_scene, success
from .scene import (
    BLOCK_SIZE,
    FAMILIES,
    GRASP_RADIUS,
    GRIPPER_RADIUS,
    HALF,
    SETTLE_TOL,
    Z_MAX,
    Z_MIN,
    Scene,
    rot_z,
    wrap_angle,
)

__all__ = [
    "FAMILIES",
    "WORDS",
    "Scene",
    "TabletopConfig",
    "TabletopEnv",
    "clip_action",
    "instruction",
    "success",
]

ACTION_DIM = 7
CONTACT_TOL = 1e-6  # fingers this close to a block side count as touching it


@dataclass
class TabletopConfig:
    """Limits of one control step, and the ``relay`` scenes' size.

    max_step:      largest move of the grasp point per axis per step (table units). A tenth
                   of the table: a pick-and-place takes about twenty steps, so an episode is
                   a few reasoning updates long and a rollout batch is quick.
    max_yaw_step:  largest yaw change per step (radians).
    relay_hops:    ``relay`` hop counts are drawn from ``1..relay_hops``: uniformly, or with
                   ``relay_hop_weights`` (one weight per hop count, normalised).
    relay_pads:    pads of a ``relay`` scene (> relay_hops: every hop reaches a new pad; 5 for
                   3 hops, so the look-ups cannot be cut short, :func:`.families.sample_scene`).
    """

    max_step: float = 0.1
    max_yaw_step: float = 0.3
    relay_hops: int = 3
    relay_pads: int = 5
    relay_hop_weights: tuple[float, ...] | None = None

    def __post_init__(self):
        if not 1 <= self.relay_hops < self.relay_pads <= 6 or self.relay_hops > 5:
            raise ValueError(f"need 1 <= relay_hops < relay_pads <= 6 and relay_hops <= 5, got "
                             f"relay_hops={self.relay_hops}, relay_pads={self.relay_pads}")
        if self.relay_hop_weights is not None:
            w = self.relay_hop_weights = tuple(float(x) for x in self.relay_hop_weights)
            if len(w) != self.relay_hops or min(w) < 0 or sum(w) <= 0 or not all(map(math.isfinite, w)):
                raise ValueError(f"relay_hop_weights needs one finite non-negative weight per hop count "
                                 f"1..{self.relay_hops}, not all zero, got {self.relay_hop_weights}")
        if not 0.0 < self.max_step <= 0.25:
            raise ValueError(f"max_step must be in (0, 0.25], got {self.max_step}")
        if not 0.0 < self.max_yaw_step <= math.pi:
            raise ValueError(f"max_yaw_step must be in (0, pi], got {self.max_yaw_step}")


def clip_action(action, config: TabletopConfig) -> np.ndarray:
    """Validate a 7-D action and clip it to the step limits; returns (7,) float64.

    Raises ValueError for a wrong shape or a non-finite entry.
    """
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(
            f"action must have shape (7,) = (dx, dy, dz, droll, dpitch, dyaw, grip), got {a.shape}"
        )
    if not np.isfinite(a).all():
        raise ValueError(f"action must be finite, got {a}")
    out = a.copy()
    out[:3] = np.clip(a[:3], -config.max_step, config.max_step)
    out[3:5] = 0.0  # roll and pitch are ignored: the gripper always points down
    out[5] = np.clip(a[5], -config.max_yaw_step, config.max_yaw_step)
    return out


def _exit_distance(rel: np.ndarray, d: np.ndarray, h: float) -> float:
    """Smallest t >= 0 with ``rel - t * d`` outside the square of half side ``h``.

    ``rel`` (2,) is the pusher relative to the pushed square's centre (inside it) and
    ``d`` (2,) the unit push direction; moving the square by ``t * d`` ends the overlap.
    """
    t = np.inf
    for k in range(2):
        if d[k] > 1e-9:
            t = min(t, (rel[k] + h) / d[k])
        elif d[k] < -1e-9:
            t = min(t, (h - rel[k]) / -d[k])
    return max(0.0, float(t))


def _pushed(scene: Scene, old_xy: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Block positions (N, 3) after the fingers move horizontally from ``old_xy`` (2,) to
    ``g`` (3,), ignoring the table edge; the scene is not changed."""
    pos = scene.block_pos.copy()  # (N, 3)
    move = g[:2] - old_xy  # (2,)
    dist = float(np.linalg.norm(move))
    if dist < 1e-9:
        return pos
    d = move / dist  # (2,) unit push direction
    free = [i for i in range(scene.n_blocks) if i != scene.held]
    reach = HALF + GRIPPER_RADIUS
    queue = []
    for i in free:
        rel = g[:2] - pos[i, :2]  # (2,) fingers relative to the block centre
        was_outside = np.abs(old_xy - pos[i, :2]).max() >= reach - CONTACT_TOL
        in_band = abs(g[2] - pos[i, 2]) < HALF
        if in_band and was_outside and np.abs(rel).max() < reach and np.dot(move, rel) < 0:
            pos[i, :2] += _exit_distance(rel, d, reach) * d
            queue.append(i)
    # a pushed block pushes the blocks ahead of it at the same level (bounded chain)
    for _ in range(scene.n_blocks * scene.n_blocks):
        if not queue:
            break
        i = queue.pop(0)
        for j in free:
            if j == i or abs(pos[i, 2] - pos[j, 2]) >= HALF:
                continue
            rel = pos[i, :2] - pos[j, :2]  # (2,)
            if np.abs(rel).max() < BLOCK_SIZE - SETTLE_TOL and np.dot(d, rel) < 0:
                pos[j, :2] += _exit_distance(rel, d, BLOCK_SIZE) * d
                queue.append(j)
    return pos


def _on_table(pos: np.ndarray) -> bool:
    """Every block footprint (pos (N, 3)) lies inside the table."""
    xy = pos[:, :2]
    return bool(((xy >= HALF - CONTACT_TOL) & (xy <= 1.0 - HALF + CONTACT_TOL)).all())


def _push(scene: Scene, old_xy: np.ndarray) -> None:
    """Push blocks that the fingers moved into (step 2 of the module docstring), in place.

    The table edge stops pushed blocks, and with them the fingers: if the full move
    would push a block off the table, the horizontal move is shortened (bisection)
    to the longest one that keeps every block on the table.
    """
    g = scene.gripper_pos.copy()  # (3,)
    pos = _pushed(scene, old_xy, g)  # (N, 3)
    if not _on_table(pos):
        move = g[:2] - old_xy  # (2,)
        lo, hi = 0.0, 1.0  # fraction of the move: lo is feasible, hi is not
        for _ in range(20):
            mid = (lo + hi) / 2
            g[:2] = old_xy + mid * move
            lo, hi = (mid, hi) if _on_table(_pushed(scene, old_xy, g)) else (lo, mid)
        g[:2] = old_xy + lo * move
        pos = _pushed(scene, old_xy, g)
    scene.gripper_pos = g
    scene.block_pos = pos


def _has_block_on_top(scene: Scene, i: int) -> bool:
    """Whether another block rests on (overlaps the footprint of, and sits above) block i."""
    for j in range(scene.n_blocks):
        dx, dy = np.abs(scene.block_pos[j, :2] - scene.block_pos[i, :2])
        above = scene.block_pos[j, 2] > scene.block_pos[i, 2] + HALF
        if j != i and above and dx < BLOCK_SIZE - SETTLE_TOL and dy < BLOCK_SIZE - SETTLE_TOL:
            return True
    return False


def _grip(scene: Scene, want_open: bool) -> None:
    """Grasp on closing, release on opening (step 3), in place."""
    if want_open:
        scene.held = -1
        scene.held_offset = np.zeros(3)
    elif scene.gripper_open and not scene.holding:
        g = scene.gripper_pos  # (3,)
        best, best_d = -1, np.inf
        for i in range(scene.n_blocks):
            b = scene.block_pos[i]  # (3,)
            near = np.linalg.norm(b[:2] - g[:2]) < GRASP_RADIUS and abs(b[2] - g[2]) < HALF
            covered = _has_block_on_top(scene, i)
            if near and not covered and np.linalg.norm(b - g) < best_d:
                best, best_d = i, float(np.linalg.norm(b - g))
        if best >= 0:
            scene.held = best
            scene.grasped[best] = True
            # block centre in the gripper frame, so the block turns with the gripper
            scene.held_offset = rot_z(scene.gripper_yaw).T @ (scene.block_pos[best] - g)
    scene.gripper_open = want_open


def _settle(scene: Scene) -> None:
    """Drop every free block onto the highest surface under it (step 4), lowest first."""
    free = [i for i in range(scene.n_blocks) if i != scene.held]
    settled: list[int] = []
    for i in sorted(free, key=lambda i: scene.block_pos[i, 2]):
        top = 0.0
        for j in settled:
            dx, dy = np.abs(scene.block_pos[j, :2] - scene.block_pos[i, :2])
            if dx < BLOCK_SIZE - SETTLE_TOL and dy < BLOCK_SIZE - SETTLE_TOL:
                top = max(top, scene.block_pos[j, 2] + HALF)
        scene.block_pos[i, 2] = top + HALF
        settled.append(i)


class TabletopEnv:
    """The kinematic tabletop: ``reset(seed, family) -> Scene``, ``step(action) -> Scene``.

    Deterministic: the same seed and family give the same scene, and the same actions
    then give the same scenes. Returned scenes are copies, safe to keep.
    """

    def __init__(self, config: TabletopConfig | None = None):
        self.config = config or TabletopConfig()
        self._scene: Scene | None = None

    @property
    def scene(self) -> Scene:
        """A copy of the current scene."""
        if self._scene is None:
            raise RuntimeError("TabletopEnv: call reset(seed, family) before using the scene")
        return self._scene.copy()

    def reset(self, seed: int, family: str | None = None) -> Scene:
        """Sample a new scene; ``family=None`` takes ``FAMILIES[seed % len(FAMILIES)]``."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        family = FAMILIES[seed % len(FAMILIES)] if family is None else family
        if family not in FAMILIES:
            raise ValueError(f"unknown family {family!r}; allowed: {FAMILIES}")
        rng = np.random.default_rng([int(seed), FAMILIES.index(family)])
        self._scene = sample_scene(rng, family, self.config.relay_hops, self.config.relay_pads,
                                   self.config.relay_hop_weights)
        return self._scene.copy()

    def set_scene(self, scene: Scene) -> Scene:
        """Continue from a given scene (e.g. one recorded in a demo); returns a copy of it."""
        if not isinstance(scene, Scene):
            raise ValueError(f"set_scene: expected a Scene, got {type(scene).__name__}")
        self._scene = scene.copy()
        return scene.copy()

    def step(self, action) -> Scene:
        """Apply one 7-D action (see the module docstring) and return the new scene."""
        if self._scene is None:
            raise RuntimeError("TabletopEnv: call reset(seed, family) before step(action)")
        a = clip_action(action, self.config)  # (7,)
        s = self._scene
        old_xy = s.gripper_pos[:2].copy()  # (2,)
        # 1. move the gripper, and the held block with it
        s.gripper_yaw = wrap_angle(s.gripper_yaw + a[5])
        g = np.clip(s.gripper_pos + a[:3], [0.0, 0.0, Z_MIN], [1.0, 1.0, Z_MAX])  # (3,)
        if s.holding:
            off = rot_z(s.gripper_yaw) @ s.held_offset  # (3,) held block centre - grasp point
            block = g + off  # (3,)
            block[:2] = np.clip(block[:2], HALF, 1.0 - HALF)
            block[2] = max(block[2], HALF)
            g = block - off
            s.block_pos[s.held] = block
        s.gripper_pos = g
        # 2. push, 3. grip, 4. settle
        if not s.holding:
            _push(s, old_xy)
        _grip(s, bool(a[6] > 0.5))
        _settle(s)
        s.t += 1
        return s.copy()
