"""A scripted expert: plans keyframes for a scene and interpolates them into 7-D actions.

Keyframes (gripper pose + grip state to reach), by family:

- pick-and-place (``pick_place``, ``stack``, ``relay`` and each stage of ``sort``):
  ``above`` (over the block at travel height, open) -> ``descend`` (grasp point at the
  block centre) -> ``grasp`` (close) -> ``lift`` -> ``carry`` (over the destination) ->
  ``lower`` (block just above its resting height) -> ``release`` (open) -> ``retreat`` (up);

``relay`` also has *imagined* keyframes (:func:`imagined_hops`): the scene as it would look
with the block carried over the pad each look-up reads (the start pad, then every pad reached
but the last), one per hop. They are never executed; they are the teacher steps of the
look-ups (see :mod:`.task`).

Between keyframes the gripper moves in a straight line at constant speed, with the
fewest steps that keep every axis within ``max_step`` and the yaw within
``max_yaw_step``; a pure grip change takes one step. Each segment is planned from the
gripper's actual pose, so float rounding never accumulates. The demo's keyframe index
``k`` is the time step at which the scene ``scenes[k]`` has reached that keyframe.

With ``noise > 0`` the demo is *perturbed* (DART, Laskey et al. 2017): every step but the
last of a segment executes the expert's action plus Gaussian noise on the translation
(std ``noise * max_step`` per axis), and the next label is the expert's action from where
the gripper actually is. The labels (``actions``) are what a policy learns; the executed
actions (``executed``) are what happened. A policy trained on clean demos only ever saw
the expert's own path, and drifted off it within a few steps of a rollout; the perturbed
demos show it how to come back. Each segment still ends exactly on its keyframe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import demo_scene_seed
from .families import relay_path
from .scene import FAMILIES, HALF, Scene, wrap_angle
from .sim import ACTION_DIM, TabletopConfig, TabletopEnv, instruction, success

Z_TRAVEL = 0.22  # grasp-point height for moves: a carried block clears a two-block stack
PLACE_DROP = 0.004  # a placed block is released this far above its resting height


@dataclass(frozen=True)
class Keyframe:
    """A gripper pose to reach: ``pos`` (3,) grasp point, ``yaw`` radians, ``open`` grip."""

    name: str
    pos: tuple[float, float, float]
    yaw: float
    open: bool


@dataclass
class Demo:
    """One expert demonstration.

    scenes:          T + 1 scenes; ``scenes[t]`` is the state before ``executed[t]``.
    actions:         (T, 7) float32 expert actions, the labels: ``actions[t]`` is what the
                     expert does from ``scenes[t]``.
    executed:        (T, 7) float32 actions that were executed (replaying them from
                     ``scenes[0]`` reproduces ``scenes`` exactly); equal to ``actions``
                     unless the demo is perturbed (``noise > 0``, see the module docstring).
    keyframes:       (K,) int64 strictly increasing time steps in ``1..T``; ``scenes[k]``
                     is the state when keyframe ``keyframe_names[i]`` is reached; the last is T.
    keyframe_names:  K names (see the module docstring).
    family, instruction, seed (``reset`` seed), success (the family's condition at the end).
    """

    scenes: list[Scene]
    actions: np.ndarray
    keyframes: np.ndarray
    keyframe_names: tuple[str, ...]
    family: str
    instruction: str
    seed: int
    success: bool
    executed: np.ndarray | None = None

    def __post_init__(self):
        if self.executed is None:
            self.executed = self.actions

    @property
    def T(self) -> int:
        """Number of actions."""
        return len(self.actions)

    @property
    def hops(self) -> int:
        """Look-ups its instruction asks (``relay``; 0 for the other families)."""
        return int(self.scenes[0].hops)


def _pick_place(xyz: np.ndarray, dest_xy: np.ndarray, rest_z: float) -> list[Keyframe]:
    """Keyframes to move the block centred at ``xyz`` (3,) to rest at ``(dest_xy, rest_z)``."""
    bx, by, bz = (float(v) for v in xyz)
    dx, dy = (float(v) for v in dest_xy)
    return [
        Keyframe("above", (bx, by, Z_TRAVEL), 0.0, True),
        Keyframe("descend", (bx, by, bz), 0.0, True),
        Keyframe("grasp", (bx, by, bz), 0.0, False),
        Keyframe("lift", (bx, by, Z_TRAVEL), 0.0, False),
        Keyframe("carry", (dx, dy, Z_TRAVEL), 0.0, False),
        Keyframe("lower", (dx, dy, rest_z + PLACE_DROP), 0.0, False),
        Keyframe("release", (dx, dy, rest_z + PLACE_DROP), 0.0, True),
        Keyframe("retreat", (dx, dy, Z_TRAVEL), 0.0, True),
    ]


def plan_keyframes(scene: Scene) -> list[Keyframe]:
    """The expert's keyframes for ``scene`` (planned once, from the initial layout)."""
    pos, fam = scene.block_pos, scene.family
    if fam in ("pick_place", "relay"):
        return _pick_place(pos[scene.subject], scene.pad_pos[scene.target], HALF)
    if fam == "stack":
        top = pos[scene.target, 2] + HALF
        return _pick_place(pos[scene.subject], pos[scene.target, :2], top + HALF)
    if fam == "sort":
        pad_of = {int(c): k for k, c in enumerate(scene.pad_colour)}
        frames: list[Keyframe] = []
        for i, c in enumerate(scene.block_colour):
            frames += _pick_place(pos[i], scene.pad_pos[pad_of[int(c)]], HALF)
        return frames
    raise ValueError(f"unknown family {fam!r}; allowed: {FAMILIES}")


def imagined_hops(scene: Scene) -> list[Scene]:
    """The imagined keyframes of a ``relay`` scene, one per look-up: copies of ``scene`` with
    the gripper closed at travel height over the pad whose marker that look-up reads (the
    start pad first, then each pad reached but the last), carrying the subject block (every
    other block where it is in ``scene``; the gripper has the ``carry`` keyframe's yaw and the
    block is marked grasped). Keyframe j thus holds the pad look-up j starts from and, in its
    marker, the pad it reaches: each thought block does one look-up, as a pointer-chase step
    holds its cell and where the cell's pointer goes. The pad the last look-up reaches is the
    real ``carry`` keyframe's, which the chain's keyframe steps then hold."""
    path = relay_path(scene)
    yaw = next(f.yaw for f in plan_keyframes(scene) if f.name == "carry")
    out = []
    for pad in path[:-1]:
        s = scene.copy()
        s.gripper_pos = np.array([*scene.pad_pos[pad], Z_TRAVEL])
        s.gripper_yaw = yaw
        s.gripper_open, s.held, s.held_offset = False, scene.subject, np.zeros(3)
        s.block_pos[scene.subject] = s.gripper_pos
        s.grasped[scene.subject] = True
        out.append(s)
    return out


def segment_actions(scene: Scene, frame: Keyframe, config: TabletopConfig) -> np.ndarray:
    """Constant-speed actions (n, 7) float32 taking the gripper of ``scene`` to ``frame``."""
    dpos = np.asarray(frame.pos) - scene.gripper_pos  # (3,)
    dyaw = wrap_angle(frame.yaw - scene.gripper_yaw)
    # 0.999: leave room for float32 rounding so no action is clipped by the simulator
    n = math.ceil(
        max(
            np.abs(dpos).max() / (config.max_step * 0.999),
            abs(dyaw) / (config.max_yaw_step * 0.999),
            1.0,
        )
    )
    step = np.zeros(7)
    step[:3] = dpos / n
    step[5] = dyaw / n
    step[6] = 1.0 if frame.open else 0.0
    return np.tile(step.astype(np.float32), (n, 1))  # (n, 7)


MAX_SEGMENT = 200  # a perturbed segment gives up after this many steps (never seen)


def run_expert(env: TabletopEnv, seed: int, family: str, noise: float = 0.0) -> Demo:
    """Reset ``env`` with ``(seed, family)``, run the expert and record the demo
    (``noise``: the perturbation std in units of ``max_step``, see the module docstring)."""
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1] (a fraction of max_step), got {noise}")
    scene = env.reset(seed, family)
    rng = np.random.default_rng([int(seed), 0xDA27])
    scenes, actions, executed, keyframes = [scene], [], [], []
    frames = plan_keyframes(scene)
    for frame in frames:
        if noise == 0.0:
            for a in segment_actions(scenes[-1], frame, env.config):
                actions.append(a)
                executed.append(a)
                scenes.append(env.step(a))
        else:
            for _ in range(MAX_SEGMENT):
                seg = segment_actions(scenes[-1], frame, env.config)
                a, e = seg[0], seg[0].copy()
                if len(seg) > 1:
                    e[:3] += (noise * env.config.max_step * rng.standard_normal(3)).astype(np.float32)
                actions.append(a)
                executed.append(e)
                scenes.append(env.step(e))
                if len(seg) == 1:
                    break
        keyframes.append(len(actions))
    return Demo(
        scenes=scenes,
        actions=np.stack(actions).astype(np.float32),  # (T, 7)
        executed=np.stack(executed).astype(np.float32),  # (T, 7)
        keyframes=np.asarray(keyframes, dtype=np.int64),  # (K,)
        keyframe_names=tuple(f.name for f in frames),
        family=family,
        instruction=instruction(scene),
        seed=int(seed),
        success=success(scenes[-1]),
    )


def make_demos(
    family: str, n: int = 100, seed: int = 0, config: TabletopConfig | None = None,
    noise: float = 0.0,
) -> list[Demo]:
    """``n`` expert demos of ``family``; demo ``i`` uses reset seed
    :func:`.config.demo_scene_seed` ``(seed, i) = seed * 1_000_003 + i``
    (``noise``: perturbed demos, see :func:`run_expert`).

    Deterministic given the arguments; distinct ``seed`` values give disjoint scene seeds
    for ``n <= 1_000_003``. Failed demos are kept, with ``success=False``.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; allowed: {FAMILIES}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    env = TabletopEnv(config)
    return [run_expert(env, demo_scene_seed(seed, i), family, noise) for i in range(n)]

def pose_actions(poses: np.ndarray, states: np.ndarray, config: TabletopConfig) -> np.ndarray:
    """Target poses (B, 7) and robot states (B, 8) -> the simulator's delta actions (B, 7) float64:
    the expert's rule (:func:`segment_actions`): a straight line to the target in the fewest
    steps within the step limits, the grip open iff the pose's grip > 0.5; a step that changes
    the grip does it in place, as the expert's grasp and release keyframes do (closing while
    moving would close somewhere the policy did not aim at)."""
    poses, states = np.asarray(poses, np.float64), np.asarray(states, np.float64)
    d = poses[:, :3] - states[:, :3]                                                 # (B, 3)
    dyaw = (poses[:, 5] - np.arctan2(states[:, 3], states[:, 4]) + np.pi) % (2 * np.pi) - np.pi
    n = np.ceil(np.maximum.reduce([np.abs(d).max(1) / (config.max_step * 0.999),
                                   np.abs(dyaw) / (config.max_yaw_step * 0.999),
                                   np.ones(len(d))]))                               # (B,)
    out = np.zeros((len(d), ACTION_DIM))
    out[:, :3] = d / n[:, None]
    out[:, 5] = dyaw / n
    out[:, 6] = (poses[:, 6] > 0.5).astype(np.float64)
    out[out[:, 6] != states[:, 5], :6] = 0.0                     # state[5]: the gripper is open
    return out


def pose_targets(demo: Demo) -> np.ndarray:
    """(T, 7) float32: the target pose of each step of ``demo``, ``(x, y, z, 0, 0, yaw, open)``
    of the keyframe its segment ends at (step t moves ``scenes[t]`` towards
    ``scenes[keyframes[j]]``, j the first keyframe after t)."""
    j = np.searchsorted(demo.keyframes, np.arange(demo.T), side="right")                 # (T,)
    out = np.zeros((demo.T, ACTION_DIM), dtype=np.float32)
    for t, k in enumerate(demo.keyframes[np.minimum(j, len(demo.keyframes) - 1)]):
        s = demo.scenes[int(k)]
        out[t, :3], out[t, 5], out[t, 6] = s.gripper_pos, s.gripper_yaw, float(s.gripper_open)
    return out
