"""The state of the kinematic tabletop: world constants, the colour palette and :class:`Scene`.

World (docs/design.md#toy-tasks, ``tabletop``): the table is the square ``[0, 1] x [0, 1]`` at
``z = 0``. Cube blocks of side :data:`BLOCK_SIZE` and flat square target pads
of side :data:`PAD_SIZE` lie on it. A parallel gripper is described by its
*grasp point* (the point between the fingertips), a yaw about the vertical
axis and an open/closed state.

Every length is in table units (the table is 1 x 1); angles are radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# ---- world constants --------------------------------------------------------------------------

BLOCK_SIZE = 0.08  # side of a cube block
HALF = BLOCK_SIZE / 2  # half side; a block resting on the table has its centre at z = HALF
PAD_SIZE = 0.14  # side of a flat target pad (pads have no thickness)
GRIPPER_RADIUS = 0.02  # horizontal radius of the fingers when they push a block
GRASP_RADIUS = 0.045  # closing with the grasp point this close (horizontally) to a centre grasps
# (a little over half a block: the open fingers span the cube with room to spare; at 0.03 the
# learned policies closed 3-4 cm off centre and missed again and again, see the task notes)
Z_MIN = 0.03  # lowest grasp point: the fingertips then touch the table
Z_MAX = 0.5  # highest grasp point
SETTLE_TOL = 1e-6  # tolerance when comparing resting heights

MARKER_SIZE = 0.06  # side of the thin marker plate lying at the centre of a relay pad
MARKER_Z = 0.004  # height of a marker's top face (decorative: blocks rest on the pad below)

#: Task family names; each is implemented in :mod:`.families`.
FAMILIES = ("pick_place", "stack", "relay", "sort")

#: Named colours used for blocks and pads, and their RGB albedo in [0, 1].
COLOURS = ("red", "green", "blue", "yellow", "purple", "orange")
PALETTE = np.array(
    [
        [0.86, 0.16, 0.14],  # red
        [0.16, 0.70, 0.22],  # green
        [0.16, 0.32, 0.90],  # blue
        [0.96, 0.86, 0.12],  # yellow
        [0.58, 0.22, 0.78],  # purple
        [0.98, 0.52, 0.08],  # orange
    ],
    dtype=np.float32,
)  # (C, 3)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation matrix about +z: (3, 3), maps gripper-frame vectors to world vectors."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(a: float) -> float:
    """Wrap an angle to ``[-pi, pi)``."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class Scene:
    """Everything the simulator, the expert and the observers need about one instant.

    Arrays (N blocks, M pads):

    - ``block_pos``    (N, 3) float64: cube centres; a block resting on the table has z = HALF.
    - ``block_colour`` (N,)   int64: indices into :data:`COLOURS`; distinct within a scene.
    - ``pad_pos``      (M, 2) float64: pad centres (pads lie at z = 0).
    - ``pad_colour``   (M,)   int64: indices into :data:`COLOURS`; distinct within a scene.
    - ``gripper_pos``  (3,)   float64: the grasp point.
    - ``held_offset``  (3,)   float64: held block centre minus grasp point, in the gripper frame.
    - ``grasped``      (N,)   bool: whether each block was grasped at any time this episode.
    - ``pad_marker``   (M,)   int64: the pad that pad m's marker names (a thin plate of that
      pad's colour lying on pad m), -1 for a pad without a marker (every family but ``relay``).

    Scalars: ``gripper_yaw`` (radians), ``gripper_open``, ``held`` (block index or -1),
    the task (``family``, ``subject``: the block the instruction names, ``target``: a pad
    index for ``pick_place``/``relay`` (for ``relay`` the pad ``hops`` marker look-ups away
    from pad ``start``), a block index for ``stack``, -1 for ``sort``) and ``t``, the number
    of steps taken since reset.
    """

    block_pos: np.ndarray
    block_colour: np.ndarray
    pad_pos: np.ndarray
    pad_colour: np.ndarray
    gripper_pos: np.ndarray
    gripper_yaw: float = 0.0
    gripper_open: bool = True
    held: int = -1
    held_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    grasped: np.ndarray | None = None
    pad_marker: np.ndarray | None = None
    family: str = "pick_place"
    subject: int = 0
    target: int = 0
    start: int = -1
    hops: int = 0
    t: int = 0

    def __post_init__(self):
        self.block_pos = np.asarray(self.block_pos, dtype=np.float64).reshape(-1, 3)  # (N, 3)
        self.block_colour = np.asarray(self.block_colour, dtype=np.int64).reshape(-1)  # (N,)
        self.pad_pos = np.asarray(self.pad_pos, dtype=np.float64).reshape(-1, 2)  # (M, 2)
        self.pad_colour = np.asarray(self.pad_colour, dtype=np.int64).reshape(-1)  # (M,)
        self.gripper_pos = np.asarray(self.gripper_pos, dtype=np.float64)  # (3,)
        self.held_offset = np.asarray(self.held_offset, dtype=np.float64)  # (3,)
        n, m = len(self.block_pos), len(self.pad_pos)
        if self.grasped is None:
            self.grasped = np.zeros(n, dtype=bool)
        self.grasped = np.asarray(self.grasped, dtype=bool).reshape(-1)  # (N,)
        if self.pad_marker is None:
            self.pad_marker = np.full(m, -1, dtype=np.int64)
        self.pad_marker = np.asarray(self.pad_marker, dtype=np.int64).reshape(-1)  # (M,)
        if len(self.pad_marker) != m or ((self.pad_marker < -1) | (self.pad_marker >= m)).any():
            raise ValueError(f"Scene: pad_marker needs one entry in [-1, {m}) per pad, got {self.pad_marker}")
        if (self.pad_marker == np.arange(m)).any():
            raise ValueError(f"Scene: a pad's marker must name another pad, got {self.pad_marker}")
        if len(self.block_colour) != n or len(self.grasped) != n:
            raise ValueError(
                f"Scene: block_pos has {n} blocks but block_colour has {len(self.block_colour)} "
                f"and grasped has {len(self.grasped)} entries; they must match"
            )
        if len(self.pad_colour) != m:
            raise ValueError(
                f"Scene: pad_pos has {m} pads but pad_colour has {len(self.pad_colour)} entries"
            )
        if self.gripper_pos.shape != (3,) or self.held_offset.shape != (3,):
            raise ValueError(
                f"Scene: gripper_pos and held_offset must have shape (3,), got "
                f"{self.gripper_pos.shape} and {self.held_offset.shape}"
            )
        for name in ("block_colour", "pad_colour"):
            c = getattr(self, name)
            if len(c) and (c.min() < 0 or c.max() >= len(COLOURS)):
                raise ValueError(f"Scene: {name} must index COLOURS (0..{len(COLOURS) - 1})")
            if len(np.unique(c)) != len(c):
                raise ValueError(f"Scene: {name} must be distinct within a scene, got {c}")
        arrays = (self.block_pos, self.pad_pos, self.gripper_pos, self.held_offset)
        if not all(np.isfinite(a).all() for a in arrays) or not np.isfinite(self.gripper_yaw):
            raise ValueError("Scene: positions, offsets and yaw must be finite")
        if not -1 <= self.held < n:
            raise ValueError(f"Scene: held must be -1 or a block index < {n}, got {self.held}")
        if self.family not in FAMILIES:
            raise ValueError(f"Scene: unknown family {self.family!r}; allowed: {FAMILIES}")
        self.gripper_yaw = float(self.gripper_yaw)
        self.gripper_open = bool(self.gripper_open)
        self.held, self.subject, self.target = int(self.held), int(self.subject), int(self.target)
        self.start, self.hops = int(self.start), int(self.hops)

    @property
    def n_blocks(self) -> int:
        return len(self.block_pos)

    @property
    def n_pads(self) -> int:
        return len(self.pad_pos)

    @property
    def holding(self) -> bool:
        return self.held >= 0

    def copy(self) -> Scene:
        """An independent copy (arrays are copied). Not validated again: the fields were checked
        when this scene was made, and a copy has exactly their values (the simulator copies
        the scene at every step, and checking every copy was a good part of making demos)."""
        new = object.__new__(Scene)
        new.__dict__.update({k: v.copy() if isinstance(v, np.ndarray) else v
                             for k, v in self.__dict__.items()})
        return new
