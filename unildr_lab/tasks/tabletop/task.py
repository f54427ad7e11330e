"""``tabletop``: the VLA toy (paper Section 4.2; ``docs/tabletop.md``) as a task of the kit.

A training example is cut from an expert demo (:func:`.expert.make_demos`) at a *reasoning
time* tau0 and a *decision time* tau = tau0 + delta (paper App. B.2: reasoning-to-action
ratios 1:1, 1:2, 1:4 are mixed in training, delta in [0, r)); k is the first keyframe after
tau0::

    x     = [instruction; image(tau0) (N_img, F_img); cloud(tau0) (N_pc, F_pc); state(tau0) (1, 8)]
    s_1.. = Step(m, hop_j(m))  for each relay hop j, m in hop_modalities   # imagined keyframes
    s     = Step("state",      state(k))      # the next keyframe, as the frozen encoders see it
    s     = Step("pointcloud", cloud(k))
    s     = Step("image",      image(k))      # (order: TabletopTaskConfig.step_order)
    y     = Piece("action", pose[tau : tau + H])  # (H, 7) target poses, normalised
    output_context = [Piece("state", state(tau))]   # what the action stream reads at tau

so a chain generated at tau0 serves the decisions tau0 .. tau0 + r - 1, each reading the
current robot state. The hop steps (``relay`` only, until the block is released) are the
look-ups: hop j is the scene imagined with the block carried over the pad that look-up j
reads (j - 1 look-ups from the start pad; :func:`.expert.imagined_hops`), seen close up
(``hop_view``): that pad and, in its marker, the pad look-up j reaches. With
``observation="decision"`` x is taken at tau instead (the ``direct`` baseline re-encodes the
observation at every decision).

**Actions are target poses.** The model's 7-D action ``(x, y, z, roll, pitch, yaw, grip)`` is
the end-effector pose the robot should head for (the pose of the keyframe whose segment the
step belongs to, :func:`pose_targets`), as in RLBench's keyframe policies; the chunk holds the
next H steps' targets. :meth:`Tabletop.to_sim_actions` turns the first one into the simulator's
delta action by the expert's own rule (straight line, fewest steps within the step limit, a
grip change in place), so a predicted pose equal to the expert's keyframe executes the
expert's action exactly. Poses are normalised per dimension, ``a_n = (a - offset) / scale``
(:meth:`Tabletop.normalise`): table positions to about [-2, 2], the grip {0, 1} to {-1, 1}.

Glossary: ``tau0`` reasoning time, ``tau`` decision time, ``r`` = ``ratio``, ``H`` =
``action_horizon``, ``k`` keyframe index into ``demo.scenes``.

Design notes (why the task looks as it does; ``docs/tabletop.md`` has the measurements):

- Target poses instead of delta actions: a delta policy must get every step's direction right
  and its errors accumulate; a target pose is read off the scene (where the block or pad is)
  and a wrong decision is corrected by the next one.
- The point cloud is encoded by the *semantic* :class:`.encoders.PaletteCloudEncoder` in its
  ``objects`` form: one token per palette colour, holding the positions of that colour's pad,
  marker and block (a stand-in for a pretrained encoder that separates objects), and
  :meth:`Tabletop.ground` flags the tokens the instruction names (a stand-in for a pretrained
  VLM's grounding of words). What is left to learn is control and the relay look-ups.
- ``standardise=True``: raw, the frozen encoders' outputs vary little across scenes, and a
  continuation target of so little variance is never learned (the model predicts the mean).
- x puts the instruction first: x is read causally, and every observation token can then read
  which block and which pad the instruction names.
- The next keyframe's steps are ``state, point cloud, image`` (``step_order``): the state block
  carries the subgoal pose the action stream needs most.
- The training demos are perturbed (DART, ``demo_noise``): on the expert's own path only, a
  policy that drifts off it never sees how to come back.
- Thought blocks of one token (``n_query=1``) and one image token (``patch`` = image size):
  every token is paid for in all three packed passes, and one keyframe step needs one token.
- ``flow_prediction="clean"`` for the thought blocks: the generator learns the keyframe blocks
  faster than with the velocity head (``experiments/tabletop_diagnose.py`` prints its errors).
- ``ode_steps=3`` for the thought blocks (the action head keeps 10), so that one reasoning
  update every four decisions does not cost control rate; ``diffusion_samples=4`` noisy draws
  of every thought block per diffusion pass (:func:`unildr_lab.masks.diffusion_mask`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from ...chain import Example, Piece, Step
from ...seeds import HELD_OUT_SEED
from ...vocab import Vocab
from .encoders import (
    FrozenCloudEncoder,
    FrozenImageEncoder,
    PaletteCloudEncoder,
    Standardiser,
    encode_state,
)
from .expert import Demo, imagined_hops, make_demos, run_expert
from .families import WORDS, roles
from .observe import STATE_DIM, local_cloud, point_cloud, render, robot_state
from .scene import FAMILIES, Scene
from .sim import ACTION_DIM, TabletopConfig, TabletopEnv

TRAIN_STREAM, EVAL_STREAM = 0x7AB1E, 0xE7AB1E      # rng namespaces of training / held-out draws
EVAL_SCENE_BASE = 10**12                            # reset seeds of held-out scenes start here
_DEMO_SEED_STRIDE = 1_000_003                       # make_demos: reset seed = seed * stride + i
OBSERVATIONS = ("reasoning", "decision")
HOP_VIEWS = ("local", "table")
STATS_DEMO_SEED, STATS_DEMOS = 424_242, 3          # the fixed sample the standardisers are fitted on
_STANDARDISERS: dict[tuple, dict[str, Standardiser]] = {}   # fitted once per encoder config
_TRAINING_DATA: dict[tuple, tuple] = {}     # (demos, pairs, encoded frames) per data config, see demos
_TRAINING_DATA_KEEP = 2                     # configs kept per process (oldest dropped first)
CLOUD_ENCODERS = ("palette", "palette-colour", "palette-objects", "random")


@dataclass
class TabletopTaskConfig:
    """Everything that defines the data and the frozen encoders (JSON-able; rebuilds the task).

    families:          task families used for training and evaluation.
    demos_per_family:  expert demos per family (paper: 100 per RLBench task).
    demo_seed:         ``make_demos`` seed of the training demos (reset seeds < 10^12).
    demo_noise:        perturbation of the training demos (DART; std as a fraction of the
                       step limit, :func:`.expert.run_expert`); demos that end unsuccessful are
                       dropped. Held-out demos (:meth:`Tabletop.sample`) are never perturbed.
    image_size, patch, image_width:   rendered image S x S, patch p, token width F_img.
    cloud_points:      N points of the sensed cloud.
    cloud_encoder:     "palette-objects" (default; :class:`.encoders.PaletteCloudEncoder` with
                       ``objects=True``: one token per palette colour, its pad, marker and
                       block positions, grounded by :meth:`Tabletop.ground`), "palette"
                       (one token per (colour, level) group), "palette-colour" (the same
                       numbers, one token per colour, table and gripper included) or "random"
                       (:class:`.encoders.FrozenCloudEncoder`: ``cloud_grid`` x ``cloud_grid``
                       cells, token width ``cloud_width``); see the design notes above.
    encoder_seed:      seed of the frozen encoders.
    step_order:        modalities of the keyframe's teacher steps s_1..s_3, in chain order. The
                       state comes first: it carries the subgoal pose the action stream needs,
                       and as z_1 it is generated from x alone, before any generated block
                       could have drifted (see DESIGN NOTES).
    hop_modalities:    modalities of each imagined ``relay`` hop keyframe's teacher steps
                       (the scene with the block carried over that hop's pad; the steps come
                       before the next real keyframe's, while the block is not yet released).
                       The point cloud (default) says which pad the block is over, so a hop
                       step holds the look-up's result as an object, not only as a position.
    hop_view:          the point cloud of a hop keyframe: "local" (default; the gripper's
                       close-up, :func:`.observe.local_cloud`: the hop's pad, the marker on
                       it and the carried block, nothing else) or "table" (the whole table,
                       as the real keyframes). Seen whole, a hop keyframe differs from the
                       scene in x by one block's position, a small part of its thought block
                       that the generator's error swamps; the close-up *is* the look-up's
                       result (this pad, and the colour its marker names next).
    action_horizon:    H, actions per chunk.
    ratios:            reasoning-to-action ratios r mixed in training (delta in [0, r)).
    reason_every:      one reasoning update per this many decisions at evaluation (paper: 4).
    observation:       "reasoning" (x at tau0, the latent policy) or "decision" (x at tau,
                       the ``direct`` policy that re-encodes at every decision).
    standardise:       put a fixed :class:`.encoders.Standardiser` after each frozen encoder
                       (fitted once on ``STATS_DEMOS`` expert demos per family of reset
                       seed ``STATS_DEMO_SEED``): features with unit variance across scenes,
                       so continuation targets are learnable (see DESIGN NOTES).
    action_scale, action_offset:  a_n = (a - offset) / scale, per action dimension.
    max_steps:         rollout step limit per family (same order as ``families``).
    family_weights:    share of each family in a training batch (same order; normalised;
                       default None: 2 for ``relay``, 1 for the others). ``relay`` gets twice
                       the others' share: its look-ups are keyed by computed
                       values, which sit on a long plateau before they are learned (as in
                       pointer-chase), while the other families need only control.
    """

    families: tuple[str, ...] = ("pick_place", "stack", "relay")
    demos_per_family: int = 100
    demo_seed: int = 0
    demo_noise: float = 0.3
    image_size: int = 32
    patch: int = 32
    image_width: int = 32
    cloud_points: int = 256
    cloud_grid: int = 4
    cloud_encoder: str = "palette-objects"
    cloud_width: int = 48
    encoder_seed: int = 1234
    step_order: tuple[str, ...] = ("state", "pointcloud", "image")
    hop_modalities: tuple[str, ...] = ("pointcloud",)
    hop_view: str = "local"
    action_horizon: int = 4
    ratios: tuple[int, ...] = (1, 2, 4)
    reason_every: int = 4
    observation: str = "reasoning"
    standardise: bool = True
    action_scale: tuple[float, ...] = (0.25, 0.25, 0.1, 1.0, 1.0, 0.5, 0.5)
    action_offset: tuple[float, ...] = (0.5, 0.5, 0.15, 0.0, 0.0, 0.0, 0.5)
    max_steps: tuple[int, ...] = (40, 40, 40)
    family_weights: tuple[float, ...] | None = None

    def __post_init__(self):
        self.families = tuple(self.families)
        self.step_order = tuple(self.step_order)
        self.hop_modalities = tuple(self.hop_modalities)
        if not self.hop_modalities or not set(self.hop_modalities) <= {"image", "pointcloud", "state"} \
                or len(set(self.hop_modalities)) != len(self.hop_modalities):
            raise ValueError(f"hop_modalities must be distinct modalities among image, pointcloud and "
                             f"state, got {self.hop_modalities}")
        if self.hop_view not in HOP_VIEWS:
            raise ValueError(f"hop_view must be one of {HOP_VIEWS}, got {self.hop_view!r}")
        if sorted(self.step_order) != ["image", "pointcloud", "state"]:
            raise ValueError(f"step_order must order image, pointcloud and state, got {self.step_order}")
        self.ratios = tuple(int(r) for r in self.ratios)
        self.action_scale = tuple(float(s) for s in self.action_scale)
        self.action_offset = tuple(float(s) for s in self.action_offset)
        self.max_steps = tuple(int(s) for s in self.max_steps)
        if self.family_weights is None:
            self.family_weights = tuple(2.0 if f == "relay" else 1.0 for f in self.families)
        self.family_weights = tuple(float(w) for w in self.family_weights)
        if len(self.family_weights) != len(self.families) or min(self.family_weights) < 0 \
                or sum(self.family_weights) <= 0:
            raise ValueError(f"family_weights needs one non-negative weight per family "
                             f"({len(self.families)}), not all zero, got {self.family_weights}")
        if not self.families or any(f not in FAMILIES for f in self.families):
            raise ValueError(f"families must be a non-empty subset of {FAMILIES}, got {self.families}")
        if len(set(self.families)) != len(self.families):
            raise ValueError(f"families must be distinct, got {self.families}")
        if len(self.max_steps) != len(self.families) or min(self.max_steps) < 1:
            raise ValueError(f"max_steps needs one positive limit per family ({len(self.families)}), "
                             f"got {self.max_steps}")
        for name in ("demos_per_family", "image_size", "patch", "image_width", "cloud_points",
                     "cloud_grid", "cloud_width", "action_horizon", "reason_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TabletopTaskConfig.{name} must be a positive int, got {v!r}")
        if not 0 <= self.demo_seed < EVAL_SCENE_BASE // (2 * _DEMO_SEED_STRIDE):
            raise ValueError(f"demo_seed must be in [0, {EVAL_SCENE_BASE // (2 * _DEMO_SEED_STRIDE)}) "
                             f"so training scenes never meet held-out ones, got {self.demo_seed}")
        if not 0.0 <= self.demo_noise <= 1.0:
            raise ValueError(f"demo_noise must be in [0, 1], got {self.demo_noise}")
        if not self.ratios or min(self.ratios) < 1:
            raise ValueError(f"ratios must be positive ints, got {self.ratios}")
        if self.cloud_encoder not in CLOUD_ENCODERS:
            raise ValueError(f"cloud_encoder must be one of {CLOUD_ENCODERS}, got {self.cloud_encoder!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if len(self.action_scale) != ACTION_DIM or len(self.action_offset) != ACTION_DIM:
            raise ValueError(f"action_scale and action_offset need {ACTION_DIM} entries")
        if min(self.action_scale) <= 0:
            raise ValueError(f"action_scale must be positive, got {self.action_scale}")
        if self.image_size % self.patch:
            raise ValueError(f"image_size={self.image_size} must be a multiple of patch={self.patch}")
        if self.cloud_points < 16:
            raise ValueError(f"cloud_points must be >= 16, got {self.cloud_points}")


@dataclass(frozen=True)
class Observation:
    """What the robot senses at one instant (raw, before the frozen encoders).

    image (S, S, 3) uint8, or None when not rendered; cloud (N, 6) float32 (xyz, rgb), or
    None; state (8,) float32 (see :func:`.observe.robot_state`).
    """

    image: np.ndarray | None
    cloud: np.ndarray | None
    state: np.ndarray


@dataclass(frozen=True)
class Encoded:
    """An observation through the frozen encoders: image (N_img, F_img), cloud (N_pc, F_pc),
    state (1, 8) float32 tensors."""

    image: Tensor
    cloud: Tensor
    state: Tensor


def cloud_seed(scene_seed: int, t: int) -> int:
    """Sampling seed of the point cloud of episode ``scene_seed`` at step ``t`` (deterministic)."""
    return int((scene_seed * 7919 + t) % 2**32)


def eval_scene_seed(data_seed: int, i: int) -> int:
    """Reset seed of held-out scene ``i`` of evaluation seed ``data_seed`` (never a training seed)."""
    return EVAL_SCENE_BASE + int(data_seed) * 100_003 + int(i)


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


def _features(e: Encoded, modality: str) -> Tensor:
    """The frozen features of one modality of an encoded frame."""
    return {"image": e.image, "pointcloud": e.cloud, "state": e.state}[modality]


class Tabletop:
    """The task: vocabulary, frozen encoders, demos, training examples and rollout evaluation.

    ``Tabletop(**fields)`` or ``Tabletop(TabletopTaskConfig(...))``; ``asdict(task.cfg)``
    rebuilds the same task.
    """

    name = "tabletop"

    def __init__(self, cfg: TabletopTaskConfig | None = None, **kw):
        if cfg is not None and kw:
            raise ValueError("pass either a TabletopTaskConfig or its fields, not both")
        self.cfg = cfg or TabletopTaskConfig(**kw)
        c = self.cfg
        self.vocab = Vocab(WORDS)
        self.image_encoder = FrozenImageEncoder(c.image_size, c.patch, c.image_width, c.encoder_seed)
        if c.cloud_encoder.startswith("palette"):
            self.cloud_encoder = PaletteCloudEncoder(per_colour=c.cloud_encoder == "palette-colour",
                                                     objects=c.cloud_encoder == "palette-objects")
        else:
            self.cloud_encoder = FrozenCloudEncoder(c.cloud_grid, c.cloud_width, c.encoder_seed + 1)
        self.sim_config = TabletopConfig()
        self._scale = torch.tensor(c.action_scale)                        # (7,)
        self._offset = torch.tensor(c.action_offset)                      # (7,)
        self._demos: list[Demo] | None = None
        self._pairs: np.ndarray | None = None                             # (P, 2) demo, tau0
        self._by_family: list[np.ndarray] | None = None                   # rows of _pairs per family
        self._encoded: dict[tuple[int, int], Encoded] = {}
        self._instr: dict[str, Tensor] = {}
        self.standardisers: dict[str, Standardiser] | None = None
        key = (c.families, c.image_size, c.patch, c.image_width, c.cloud_points, c.cloud_grid,
               c.cloud_encoder, c.cloud_width, c.encoder_seed)
        self._data_key = (*key, c.standardise, c.demos_per_family, c.demo_seed, c.demo_noise,
                          c.hop_view)
        if c.standardise:
            if key not in _STANDARDISERS:
                _STANDARDISERS[key] = self._fit_standardisers()
            self.standardisers = _STANDARDISERS[key]

    def _fit_standardisers(self) -> dict[str, Standardiser]:
        """Standardisers of the three encoders, fitted on every step of ``STATS_DEMOS`` expert
        demos per family (reset seeds from ``STATS_DEMO_SEED``, never a held-out scene)."""
        raw = []
        for f in self.cfg.families:
            for demo in make_demos(f, STATS_DEMOS, STATS_DEMO_SEED, self.sim_config):
                raw += [self._encode_raw(self.observe(sc, demo.seed)) for sc in demo.scenes]
        return {m: Standardiser(torch.stack([getattr(e, m) for e in raw]))
                for m in ("image", "cloud", "state")}

    def for_config(self, model_cfg) -> Tabletop:
        """This task as a model of ``model_cfg`` should be trained on: x at tau0 for the latent
        policy, at tau for ``reasoning=False`` (the hook ``runs.train`` could call)."""
        want = "reasoning" if model_cfg.reasoning else "decision"
        if want == self.cfg.observation:
            return self
        return Tabletop(TabletopTaskConfig(**{**asdict(self.cfg), "observation": want}))

    # --- shapes --------------------------------------------------------------------------
    @property
    def feature_dims(self) -> dict[str, int]:
        return {"image": self.cfg.image_width, "pointcloud": self.cloud_encoder.width + 3 * self.grounded,
                "state": STATE_DIM}

    @property
    def grounded(self) -> bool:
        """Whether the point-cloud tokens carry the instruction's roles (``palette-objects``)."""
        return self.cfg.cloud_encoder == "palette-objects"

    def ground(self, cloud: Tensor, instruction: str) -> Tensor:
        """Object tokens (P, F) -> (P, F + 3): each colour's token gets three flags, whether the
        instruction names that colour's block as the subject, that colour as the goal (pad or
        block) and that colour's pad as the relay start (:func:`.families.roles`).

        The stand-in for a pretrained VLM's grounding of words in the scene: with it, which
        object "the red block" is costs nothing to learn (learning that from scratch took the
        first design thousands of steps in every family, none of it the method); what is left
        to learn is the control and, for ``relay``, the marker look-ups themselves."""
        if not self.grounded:
            return cloud
        flags = torch.zeros(cloud.shape[0], 3)                                         # (P, 3)
        for j, c in enumerate(roles(instruction)):
            if c >= 0:
                flags[c, j] = 1.0
        return torch.cat((cloud, flags), dim=1)

    def max_steps(self, family: str) -> int:
        return self.cfg.max_steps[self.cfg.families.index(family)]

    # --- observations --------------------------------------------------------------------
    def observe(self, scene: Scene, seed: int, full: bool = True) -> Observation:
        """Render and sense ``scene`` of episode ``seed`` (``full=False``: the state only)."""
        state = robot_state(scene)
        if not full:
            return Observation(None, None, state)
        cloud = point_cloud(scene, self.cfg.cloud_points, cloud_seed(seed, scene.t))
        return Observation(render(scene, self.cfg.image_size), cloud, state)

    def encode(self, obs: Observation) -> Encoded:
        """The frozen encoders on a full observation (the palette cloud encoder also gets the
        grasp point, from the proprioceptive state, for its gripper-relative positions), then
        the fixed standardisers (``cfg.standardise``)."""
        e = self._encode_raw(obs)
        if self.standardisers is None:
            return e
        n = self.standardisers
        return Encoded(n["image"](e.image), n["cloud"](e.cloud), n["state"](e.state))

    def encode_state(self, state: np.ndarray) -> Tensor:
        """The robot state (8,) as the model reads it: one token (1, 8), standardised like
        :meth:`encode`'s (the action stream's output context at every decision)."""
        s = encode_state(state)
        return s if self.standardisers is None else self.standardisers["state"](s)

    def _encode_raw(self, obs: Observation) -> Encoded:
        if obs.image is None or obs.cloud is None:
            raise ValueError("encode: the observation has no image / point cloud (observe(full=True))")
        if isinstance(self.cloud_encoder, PaletteCloudEncoder):
            cloud = self.cloud_encoder(obs.cloud, obs.state[:3])
        else:
            cloud = self.cloud_encoder(obs.cloud)
        return Encoded(self.image_encoder(obs.image), cloud, encode_state(obs.state))

    def instruction_ids(self, text: str) -> Tensor:
        if text not in self._instr:
            self._instr[text] = self.vocab.encode(text)
        return self._instr[text]

    def inputs(self, enc: Encoded, instruction: str) -> list[Piece]:
        """x = [instruction; image; point cloud; state]: x is read causally, so the
        instruction comes first and every observation token can read it (which block, which
        pad); behind the observation, the instruction could only be matched to it by the
        tokens after it."""
        return [Piece("text", self.instruction_ids(instruction)), Piece("image", enc.image),
                Piece("pointcloud", self.ground(enc.cloud, instruction)), Piece("state", enc.state)]

    # --- actions -------------------------------------------------------------------------
    def normalise(self, actions: Tensor) -> Tensor:
        """(.., 7) simulator actions -> roughly unit-scale targets of the flow head."""
        return (actions - self._offset) / self._scale

    def unnormalise(self, actions: Tensor) -> Tensor:
        """(.., 7) flow-head output -> target poses."""
        return actions * self._scale + self._offset

    def to_sim_actions(self, poses: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Target poses (B, 7) and robot states (B, 8) -> the simulator's delta actions (B, 7):
        the expert's rule (:func:`.expert.segment_actions`): a straight line to the target in the
        fewest steps within the step limits, the grip open iff the pose's grip > 0.5; a step
        that changes the grip does it in place, as the expert's grasp and release keyframes do
        (closing while moving would close somewhere the policy did not aim at)."""
        poses, states = np.asarray(poses, np.float64), np.asarray(states, np.float64)
        c = self.sim_config
        d = poses[:, :3] - states[:, :3]                                                 # (B, 3)
        dyaw = (poses[:, 5] - np.arctan2(states[:, 3], states[:, 4]) + np.pi) % (2 * np.pi) - np.pi
        n = np.ceil(np.maximum.reduce([np.abs(d).max(1) / (c.max_step * 0.999),
                                       np.abs(dyaw) / (c.max_yaw_step * 0.999),
                                       np.ones(len(d))]))                               # (B,)
        out = np.zeros((len(d), ACTION_DIM))
        out[:, :3] = d / n[:, None]
        out[:, 5] = dyaw / n
        out[:, 6] = (poses[:, 6] > 0.5).astype(np.float64)
        out[out[:, 6] != states[:, 5], :6] = 0.0                 # state[5]: the gripper is open
        return out

    # --- demos and examples --------------------------------------------------------------
    @property
    def demos(self) -> list[Demo]:
        """The training demos (made once, lazily; deterministic given the config).

        The demos and their encoded frames are shared by every task of this process with the
        same data and encoder fields (``_TRAINING_DATA``): ``for_config``'s copy, and the runs
        one ``reproduce`` worker trains one after another, render and encode each frame once
        (about 24k frames at the default size, a good part of a short run's time)."""
        if self._demos is None:
            if self._data_key not in _TRAINING_DATA:
                c = self.cfg
                demos = [d for f in c.families
                         for d in make_demos(f, c.demos_per_family, c.demo_seed, self.sim_config,
                                             c.demo_noise) if d.success]
                pairs = np.array([(i, t) for i, d in enumerate(demos) for t in range(d.T)],
                                 dtype=np.int64)
                while len(_TRAINING_DATA) >= _TRAINING_DATA_KEEP:
                    _TRAINING_DATA.pop(next(iter(_TRAINING_DATA)))
                _TRAINING_DATA[self._data_key] = (demos, pairs, {})
            self._demos, self._pairs, self._encoded = _TRAINING_DATA[self._data_key]
        return self._demos

    def _demo_memo(self, d: int, what, make):
        """``make(demo)`` for training demo ``d``, computed once per process (the shared memo)."""
        demos = self.demos          # binds the shared frame memo
        key = (d, what)
        if key not in self._encoded:
            self._encoded[key] = make(demos[d])
        return self._encoded[key]

    def _demo_targets(self, d: int) -> np.ndarray:
        return self._demo_memo(d, "targets", pose_targets)

    def _demo_hops(self, d: int) -> list[Encoded]:
        return self._demo_memo(d, "hops", self.hop_frames)

    def _demo_encoded(self, d: int, t: int) -> Encoded:
        return self._demo_memo(d, t, lambda demo: self.encode(self.observe(demo.scenes[t], demo.seed)))

    def hop_frames(self, demo: Demo) -> list[Encoded]:
        """The encoded imagined keyframes of a ``relay`` demo, one per hop (imagined from its
        initial scene, so the same at every tau0; empty for other families)."""
        if demo.family != "relay":
            return []
        return [self.encode(self.observe_hop(s, demo.seed)) for s in imagined_hops(demo.scenes[0])]

    def observe_hop(self, scene: Scene, seed: int) -> Observation:
        """An imagined hop keyframe as its teacher steps see it: :meth:`observe`, with the
        gripper's close-up cloud for ``hop_view="local"`` (see :class:`TabletopTaskConfig`)."""
        obs = self.observe(scene, seed)
        if self.cfg.hop_view == "table":
            return obs
        cloud = local_cloud(scene, self.cfg.cloud_points, cloud_seed(seed, scene.t))
        return Observation(obs.image, cloud, obs.state)

    def example_from_demo(self, demo: Demo, tau0: int, ratio: int, delta: int,
                          encoded=None, hops=None, targets=None) -> Example:
        """The example of ``demo`` at reasoning time ``tau0``, decision time ``tau0 + delta``
        (clipped to the last action); see the module docstring. ``encoded(t)`` gives the
        :class:`Encoded` observation at step t (default: encode ``demo.scenes[t]``), ``hops``
        the demo's :meth:`hop_frames`, ``targets`` its :func:`pose_targets` (default: computed)."""
        if not 0 <= tau0 < demo.T:
            raise ValueError(f"tau0 must be in [0, {demo.T}), got {tau0}")
        if encoded is None:
            def encoded(t):
                return self.encode(self.observe(demo.scenes[t], demo.seed))
        H = self.cfg.action_horizon
        tau = min(tau0 + delta, demo.T - 1)
        j = int(np.searchsorted(demo.keyframes, tau0, side="right"))     # first keyframe > tau0
        k = int(demo.keyframes[j])
        e_x = encoded(tau if self.cfg.observation == "decision" else tau0)
        e_k, e_tau = encoded(k), encoded(tau)
        targets = pose_targets(demo) if targets is None else targets     # (T, 7)
        chunk = targets[tau: tau + H]                                      # (<=H, 7)
        if len(chunk) < H:   # past the end: stay at the last pose
            chunk = np.concatenate([chunk, np.repeat(targets[-1:], H - len(chunk), 0)])
        y = self.normalise(torch.from_numpy(np.ascontiguousarray(chunk)))  # (H, 7) target poses
        steps = []

        def feats(e: Encoded, m: str) -> Tensor:
            f = _features(e, m)
            return self.ground(f, demo.instruction) if m == "pointcloud" else f

        if demo.family == "relay" and tau0 < demo.keyframes[demo.keyframe_names.index("release")]:
            for e_h in (self.hop_frames(demo) if hops is None else hops):
                steps += [Step(m, feats(e_h, m)) for m in self.cfg.hop_modalities]
        steps += [Step(m, feats(e_k, m)) for m in self.cfg.step_order]
        meta = {"family": demo.family, "seed": demo.seed, "tau0": tau0, "tau": tau, "ratio": ratio,
                "keyframe": k, "keyframe_name": demo.keyframe_names[j],
                "hops": int(demo.scenes[0].hops)}
        return Example(self.inputs(e_x, demo.instruction), steps, Piece("action", y), meta,
                       output_context=[Piece("state", e_tau.state)])

    def batch(self, step: int, batch_size: int, seed: int) -> list[Example]:
        """Training batch number ``step``: a family per example by ``cfg.family_weights``,
        then a (demo, tau0) pair uniform over that family's demo steps, a ratio from
        ``cfg.ratios`` and delta in [0, r); a pure function of (seed, step)."""
        demos = self.demos
        rng = np.random.default_rng((TRAIN_STREAM, seed, step))
        if self._by_family is None:
            fam = np.array([self.cfg.families.index(demos[d].family) for d in self._pairs[:, 0]])
            self._by_family = [np.flatnonzero(fam == f) for f in range(len(self.cfg.families))]
        w = np.array(self.cfg.family_weights) * np.array([len(r) > 0 for r in self._by_family])
        fams = rng.choice(len(w), size=batch_size, p=w / w.sum())                       # (B,)
        rows = self._pairs[[r[rng.integers(len(r))] for r in (self._by_family[f] for f in fams)]]
        out = []
        for d, tau0 in rows.tolist():
            r = int(rng.choice(self.cfg.ratios))
            delta = int(rng.integers(r))
            out.append(self.example_from_demo(demos[d], tau0, r, delta,
                                              lambda t, d=d: self._demo_encoded(d, t),
                                              self._demo_hops(d), self._demo_targets(d)))
        return out

    def sample(self, n: int, seed: int) -> list[Example]:
        """``n`` held-out examples (demos on held-out scenes, families in turn), the same for
        the same seed; for losses and latent-space analyses (rollouts: :meth:`evaluate`)."""
        rng = np.random.default_rng((EVAL_STREAM, seed))
        env = TabletopEnv(self.sim_config)
        out = []
        for i in range(n):
            fam = self.cfg.families[i % len(self.cfg.families)]
            demo = run_expert(env, eval_scene_seed(seed, i), fam)
            r = int(rng.choice(self.cfg.ratios))
            out.append(self.example_from_demo(demo, int(rng.integers(demo.T)), r, int(rng.integers(r))))
        return out

    # --- presets -------------------------------------------------------------------------
    def model_preset(self) -> dict:
        """UniLaDiRConfig fields of this toy, shared by every variant: the MoT action expert,
        thought blocks of one token (as pointer-chase: each block carries one keyframe's
        step), room for the longest relay chain (hops + the next keyframe's three steps);
        ``ode_steps=3``, ``diffusion_samples=4``: see the design notes (``l2`` / ``cosine``
        keep one draw, :func:`unildr_lab.runs.model_config`)."""
        hops = self.sim_config.relay_hops if "relay" in self.cfg.families else 0
        return dict(output="action", mot=True, action_dim=ACTION_DIM,
                    action_horizon=self.cfg.action_horizon, hidden_size=64, num_layers=3,
                    num_heads=4, d_latent=16, n_query=1,
                    max_blocks=hops * len(self.cfg.hop_modalities) + len(self.cfg.step_order),
                    max_answer_tokens=1,
                    max_target_tokens=max(8, self.cloud_encoder.n_tokens, self.image_encoder.n_tokens),
                    ode_steps=3, action_steps=10, flow_prediction="clean", action_prediction="clean",
                    diffusion_samples=4)

    def train_preset(self) -> dict:
        """TrainConfig fields of this toy, shared by every variant."""
        return dict(steps=3000, batch_size=32, lr=3e-3)

    # --- evaluation ----------------------------------------------------------------------
    def eval_episodes(self, n: int, data_seed: int) -> tuple[list[int], list[str]]:
        """Held-out ``(reset seeds, families)`` of ``n`` rollouts, families in turn."""
        fams = [self.cfg.families[i % len(self.cfg.families)] for i in range(n)]
        return [eval_scene_seed(data_seed, i) for i in range(n)], fams

    def evaluate(self, model, n: int = 100, data_seed: int = HELD_OUT_SEED, intervention: str = "intact",
                 progress: bool = False, batch_size: int = 100, timing: bool = True,
                 timed_decisions: int = 160) -> dict:
        """Closed-loop success of ``n`` held-out rollouts and the control rate; see
        :func:`.rollout.evaluate_rollouts` for the keys."""
        from .rollout import evaluate_rollouts
        return evaluate_rollouts(model, self, n=n, data_seed=data_seed, intervention=intervention,
                                 progress=progress, batch_size=batch_size, timing=timing,
                                 timed_decisions=timed_decisions)


__all__ = ["Encoded", "Observation", "Tabletop", "TabletopTaskConfig", "cloud_seed",
           "eval_scene_seed"]
