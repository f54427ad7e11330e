"""The tabletop task's configuration and the records it passes around: :class:`TabletopTaskConfig`
(everything that defines the data and the frozen encoders; JSON-able), :class:`Observation` (what
the robot senses), :class:`Encoded` (an observation through the frozen encoders), and the seeds of
point clouds and held-out scenes. The task itself is :class:`.task.Tabletop`; why it is
configured as it is, ``docs/tabletop.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import Tensor

from .scene import FAMILIES
from .sim import ACTION_DIM, TabletopConfig

TRAIN_STREAM, EVAL_STREAM = 0x7AB1E, 0xE7AB1E      # rng namespaces of training / held-out draws
EVAL_SCENE_BASE = 10**12                            # reset seeds of held-out scenes start here
_DEMO_SEED_STRIDE = 1_000_003                       # demo_scene_seed: seed * stride + i
OBSERVATIONS = ("reasoning", "decision")
INSTRUCTION_WORDS = ("content", "all")
HOP_VIEWS = ("local", "table")
STEP_CLOUDS = ("pooled", "objects")
CLOUD_ENCODERS = ("palette", "palette-colour", "palette-objects", "random")


#: The preset's training mix (docs/tabletop.md): each family's share of a batch (1 for a family
#: not named), its demo count (1000 for one not named), and the share of each relay hop count
#: at ``relay_hops=3`` (1-hop relays 5/9 of the relays).
PRESET_FAMILY_WEIGHTS = {"relay": 8.0, "stack": 2.0}
PRESET_DEMOS = {"relay": 1800}
PRESET_HOP_WEIGHTS = (5.0, 2.0, 2.0)


def carry_hop_weights(weights: tuple[float, ...] | None, hops: int) -> tuple[float, ...] | None:
    """A training hop mix given for one hop count, at ``relay_hops=hops``: the 1-hop relays keep
    their share and the deeper hop counts share the rest alike. A mix of ``hops`` weights is
    kept as given; uniform (None) stays uniform, and so does every mix at one hop."""
    if weights is None or len(weights) == hops:
        return None if weights is None else tuple(weights)
    if hops == 1:
        return None
    first = weights[0] / sum(weights)
    return (first, *[(1 - first) / (hops - 1)] * (hops - 1))


@dataclass
class TabletopTaskConfig:
    """Everything that defines the data and the frozen encoders (JSON-able; rebuilds the task).

    families:          task families used for training and evaluation.
    demos_per_family:  expert demos per family, or one count per family (same order; the
                       paper has 100 per RLBench task). Default None: 1000 per family, 1800
                       relays (1000 of 1 hop under the preset's hop mix). With 100 relay
                       scenes the latent policy learned each training scene's look-ups and
                       not the look-up itself (``experiments/tabletop_diagnose.py --hops N
                       --train-scenes`` against held-out scenes); a look-up keyed by a
                       computed value generalises only from many distinct scenes, as
                       pointer-chase's does from its thousand-odd grids (docs/tabletop.md).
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
                       could have drifted.
    step_cloud:        a point-cloud teacher step (the keyframe's, and a hop's where
                       ``hop_modalities`` has one) as "pooled" (default: one token, the mean of
                       the cloud's tokens, as an image step is one token) or "objects" (every
                       token, as ``x`` reads the cloud). Between ``x`` and a keyframe only the
                       carried block and the gripper move, so the mean still says where they
                       went, given the scene in ``x``; and every pass that reads the step
                       reads one token instead of the cloud's N_pc.
    hop_modalities:    modalities of each imagined ``relay`` hop keyframe's teacher steps
                       (the block carried over the pad that look-up reads; the steps come
                       before the next real keyframe's, while the block is not yet released).
                       The robot state (default) puts the gripper over that pad: its thought
                       blocks spread across scenes as widely as the real keyframes' state
                       blocks, which the generator does produce, while the point-cloud hop
                       blocks of one scene's pads lie closer together than the generator's
                       error (``experiments/tabletop_diagnose.py --hops``); a state block is
                       also one token in every pass instead of six.
    hop_view:          the point cloud of a hop keyframe: "local" (default; the gripper's
                       close-up, :func:`.observe.local_cloud`: the hop's pad, the marker on
                       it and the carried block, nothing else) or "table" (the whole table,
                       as the real keyframes). Seen whole, a hop keyframe differs from the
                       scene in x by one block's position, a small part of its thought block
                       that the generator's error swamps; the close-up *is* the look-up's
                       result (this pad, and the colour its marker names next).
    instruction_words: "content" (default; :func:`.families.content_words`: the verb and the
                       slots, 3-4 tokens) or "all" (the whole sentence, 8-13 tokens). The
                       instruction's tokens are read in two passes of every training step;
                       the function words carry nothing the template does not fix.
    action_horizon:    H, actions per chunk.
    ratios:            reasoning-to-action ratios r mixed in training (delta in [0, r)).
    reason_every:      one reasoning update per this many decisions at evaluation (paper: 4).
    observation:       "reasoning" (x at tau0, the latent policy) or "decision" (x at tau,
                       the ``direct`` policy that re-encodes at every decision).
    standardise:       put a fixed :class:`.encoders.Standardiser` after each frozen encoder
                       (fitted once on ``STATS_DEMOS`` expert demos per family of reset
                       seed ``STATS_DEMO_SEED``): features with unit variance across scenes,
                       so continuation targets are learnable (docs/tabletop.md).
    action_scale, action_offset:  a_n = (a - offset) / scale, per action dimension.
    max_steps:         rollout step limit per family (same order as ``families``).
    relay_hops, relay_pads:  the look-up family's knob: hop counts uniform in
                       ``1..relay_hops`` over scenes of ``relay_pads`` pads (the simulator's
                       :class:`.sim.TabletopConfig`, whose defaults these are; training demos,
                       held-out scenes and the chain's ``max_blocks`` all follow them).
    relay_hop_weights: the share of each hop count 1..``relay_hops`` among the training relay
                       demos (normalised; None: uniform). The default, ``PRESET_HOP_WEIGHTS``
                       (5 : 2 : 2), is carried to another ``relay_hops`` by
                       :func:`carry_hop_weights`; a mix passed in must have one weight per
                       hop count. `direct` learns the single look-up only from about three
                       times the 1-hop relays the latent policy needs, so the 1-hop relays
                       take most of them and the deeper ones keep the latent policy's share
                       (docs/tabletop.md). Held-out relays stay uniform
                       (``Tabletop.eval_sim_config``), so relay success, and each hop count's
                       number of rollouts, mean the same under every mix.
    relay_curriculum:  the training step from which relays of 2, 3, ... hops are drawn, one per
                       hop count above 1 (non-decreasing; empty, the default: every hop count
                       from the first step). ``(1000, 2000)`` draws 1-hop relays alone for 1000
                       steps, then up to 2 hops, then all; ``(1000, 1000)`` 1-hop alone, then
                       all. Held-out relays are always of 1..``relay_hops`` hops, and both
                       policies train on the same schedule. A trial knob, off in the preset: it
                       asks whether ``direct``, which misses even the 1-hop relays within the
                       preset's mix, learns them if they come first, and what that costs the
                       latent policy (docs/tabletop.md has the answer).
    family_weights:    share of each family in a training batch (same order; normalised;
                       default None: 8 for ``relay``, 2 for ``stack``, 1 for the others).
                       ``relay`` takes most of each batch: its look-ups are keyed by computed
                       values, which sit on a long plateau before they are learned (as in
                       pointer-chase), and `direct` needs many 1-hop relays to learn even one
                       look-up; of the families that need only control, stacking asks the
                       most precise place pose (docs/tabletop.md).
    """

    families: tuple[str, ...] = ("pick_place", "stack", "relay")
    demos_per_family: int | tuple[int, ...] | None = None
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
    step_cloud: str = "pooled"
    hop_modalities: tuple[str, ...] = ("state",)
    hop_view: str = "local"
    instruction_words: str = "content"
    action_horizon: int = 4
    ratios: tuple[int, ...] = (1, 2, 4)
    reason_every: int = 4
    observation: str = "reasoning"
    standardise: bool = True
    action_scale: tuple[float, ...] = (0.25, 0.25, 0.1, 1.0, 1.0, 0.5, 0.5)
    action_offset: tuple[float, ...] = (0.5, 0.5, 0.15, 0.0, 0.0, 0.0, 0.5)
    max_steps: tuple[int, ...] = (40, 40, 40)
    relay_hops: int = 3
    relay_pads: int = 5
    relay_hop_weights: tuple[float, ...] | None = PRESET_HOP_WEIGHTS
    relay_curriculum: tuple[int, ...] = ()
    family_weights: tuple[float, ...] | None = None

    def __post_init__(self):
        self.families = tuple(self.families)
        self.step_order = tuple(self.step_order)
        self.hop_modalities = tuple(self.hop_modalities)
        if not self.hop_modalities or not set(self.hop_modalities) <= {"image", "pointcloud", "state"} \
                or len(set(self.hop_modalities)) != len(self.hop_modalities):
            raise ValueError(f"hop_modalities must be distinct modalities among image, pointcloud and "
                             f"state, got {self.hop_modalities}")
        if self.step_cloud not in STEP_CLOUDS:
            raise ValueError(f"step_cloud must be one of {STEP_CLOUDS}, got {self.step_cloud!r}")
        if self.hop_view not in HOP_VIEWS:
            raise ValueError(f"hop_view must be one of {HOP_VIEWS}, got {self.hop_view!r}")
        if sorted(self.step_order) != ["image", "pointcloud", "state"]:
            raise ValueError(f"step_order must order image, pointcloud and state, got {self.step_order}")
        self.ratios = tuple(int(r) for r in self.ratios)
        self.action_scale = tuple(float(s) for s in self.action_scale)
        self.action_offset = tuple(float(s) for s in self.action_offset)
        self.max_steps = tuple(int(s) for s in self.max_steps)
        if self.family_weights is None:
            self.family_weights = tuple(PRESET_FAMILY_WEIGHTS.get(f, 1.0) for f in self.families)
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
        if self.demos_per_family is None:
            self.demos_per_family = tuple(PRESET_DEMOS.get(f, 1000) for f in self.families)
        if isinstance(self.demos_per_family, list | tuple):
            self.demos_per_family = tuple(self.demos_per_family)
            if len(self.demos_per_family) != len(self.families) or any(
                    isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in self.demos_per_family):
                raise ValueError(f"demos_per_family needs a positive int, or one per family "
                                 f"({len(self.families)}), got {self.demos_per_family}")
        elif isinstance(self.demos_per_family, bool) or not isinstance(self.demos_per_family, int) \
                or self.demos_per_family < 1:
            raise ValueError(f"demos_per_family must be a positive int or one per family, "
                             f"got {self.demos_per_family!r}")
        if max(self.demos(f) for f in self.families) > _DEMO_SEED_STRIDE:
            raise ValueError(f"demos_per_family must be at most {_DEMO_SEED_STRIDE} "
                             "(demo seeds would overlap)")
        for name in ("image_size", "patch", "image_width", "cloud_points",
                     "cloud_grid", "cloud_width", "action_horizon", "reason_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TabletopTaskConfig.{name} must be a positive int, got {v!r}")
        if not 0 <= self.demo_seed < EVAL_SCENE_BASE // (2 * _DEMO_SEED_STRIDE):
            raise ValueError(f"demo_seed must be in [0, {EVAL_SCENE_BASE // (2 * _DEMO_SEED_STRIDE)}) "
                             f"so training scenes never meet held-out ones, got {self.demo_seed}")
        if not 0.0 <= self.demo_noise <= 1.0:
            raise ValueError(f"demo_noise must be in [0, 1], got {self.demo_noise}")
        if any(isinstance(v, bool) or not isinstance(v, int) for v in (self.relay_hops, self.relay_pads)):
            raise ValueError(f"relay_hops and relay_pads must be ints, got {self.relay_hops!r}, "
                             f"{self.relay_pads!r}")
        self.relay_curriculum = c = tuple(self.relay_curriculum)
        steps_ok = all(not isinstance(v, bool) and isinstance(v, int) and v >= 0 for v in c)
        if c and (len(c) != self.relay_hops - 1 or not steps_ok or list(c) != sorted(c)):
            raise ValueError(f"relay_curriculum must be empty or {self.relay_hops - 1} non-decreasing "
                             f"training steps (one per hop count 2..{self.relay_hops}), got {c!r}")
        if self.relay_hop_weights is PRESET_HOP_WEIGHTS:        # the default, not a mix passed in
            self.relay_hop_weights = carry_hop_weights(PRESET_HOP_WEIGHTS, self.relay_hops)
        if self.relay_hop_weights is not None:
            self.relay_hop_weights = TabletopConfig(
                relay_hops=self.relay_hops, relay_pads=self.relay_pads,
                relay_hop_weights=self.relay_hop_weights).relay_hop_weights    # names a bad one
        TabletopConfig(relay_hops=self.relay_hops, relay_pads=self.relay_pads)   # names a bad pair
        if not self.ratios or min(self.ratios) < 1:
            raise ValueError(f"ratios must be positive ints, got {self.ratios}")
        if self.cloud_encoder not in CLOUD_ENCODERS:
            raise ValueError(f"cloud_encoder must be one of {CLOUD_ENCODERS}, got {self.cloud_encoder!r}")
        if self.instruction_words not in INSTRUCTION_WORDS:
            raise ValueError(f"instruction_words must be one of {INSTRUCTION_WORDS}, "
                             f"got {self.instruction_words!r}")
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

    def relay_hops_at(self, step: int) -> int:
        """The most look-ups a relay of training batch ``step`` asks: 1 plus the hop counts above
        1 whose ``relay_curriculum`` step it has reached (``relay_hops`` without a curriculum)."""
        c = self.relay_curriculum
        return 1 + sum(step >= s for s in c) if c else self.relay_hops

    def demos(self, family: str) -> int:
        """The number of expert demos of ``family`` (``demos_per_family``, or its entry)."""
        if isinstance(self.demos_per_family, tuple):
            return self.demos_per_family[self.families.index(family)]
        return self.demos_per_family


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


def demo_scene_seed(demo_seed: int, i: int) -> int:
    """Reset seed of training demo ``i`` of ``make_demos(..., seed=demo_seed)``."""
    return int(demo_seed) * _DEMO_SEED_STRIDE + int(i)


def eval_scene_seed(data_seed: int, i: int) -> int:
    """Reset seed of held-out scene ``i`` of evaluation seed ``data_seed`` (never a training seed)."""
    return EVAL_SCENE_BASE + int(data_seed) * 100_003 + int(i)
