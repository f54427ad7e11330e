"""``tabletop``: the VLA toy (paper Section 4.2; ``docs/tabletop.md``) as a task of the kit.

A training example is cut from an expert demo (:func:`.expert.make_demos`) at a *reasoning
time* tau0 and a *decision time* tau = tau0 + delta (paper App. B.2: reasoning-to-action
ratios 1:1, 1:2, 1:4 are mixed in training, delta in [0, r)); k is the first keyframe after
tau0::

    x     = [instruction; image(tau0) (N_img, F_img); cloud(tau0) (N_pc, F_pc); state(tau0) (1, 8)]
    s_1.. = Step(m, hop_j(m))  for each relay hop j, m in hop_modalities   # imagined keyframes
    s     = Step("state",      state(k))      # the next keyframe, as the frozen encoders see it
    s     = Step("pointcloud", cloud(k))      # pooled to one token (step_cloud)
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

Why the task looks as it does (target poses, object tokens and grounding, standardised
features, the close-up hop keyframes, the presets): ``docs/tabletop.md``.
"""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np
import torch
from torch import Tensor

from ...chain import Example, Piece, Step
from ...seeds import HELD_OUT_SEED
from ...vocab import Vocab
from .config import (
    EVAL_STREAM,
    TRAIN_STREAM,
    Encoded,
    Observation,
    TabletopTaskConfig,
    cloud_seed,
    eval_scene_seed,
)
from .encoders import (
    FrozenCloudEncoder,
    FrozenImageEncoder,
    PaletteCloudEncoder,
    Standardiser,
    encode_state,
)
from .expert import Demo, imagined_hops, make_demos, pose_actions, pose_targets, run_expert
from .families import WORDS, content_words, roles
from .observe import STATE_DIM, local_cloud, point_cloud, render, robot_state
from .scene import Scene
from .sim import ACTION_DIM, TabletopConfig, TabletopEnv
from .training_data import TrainingData

STATS_DEMO_SEED, STATS_DEMOS = 424_242, 3          # the fixed sample the standardisers are fitted on
_STANDARDISERS: dict[tuple, dict[str, Standardiser]] = {}   # fitted once per encoder config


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
        self.sim_config = TabletopConfig(relay_hops=c.relay_hops, relay_pads=c.relay_pads,
                                         relay_hop_weights=c.relay_hop_weights)   # training scenes
        # held-out scenes: every hop count alike, so relay success means the same under any mix
        self.eval_sim_config = replace(self.sim_config, relay_hop_weights=None)
        self._scale = torch.tensor(c.action_scale)                        # (7,)
        self._offset = torch.tensor(c.action_offset)                      # (7,)
        self._data: TrainingData | None = None                            # made lazily: demos
        self._instr: dict[str, Tensor] = {}
        self._flags: dict[str, Tensor] = {}
        self.standardisers: dict[str, Standardiser] | None = None
        key = (c.families, c.image_size, c.patch, c.image_width, c.cloud_points, c.cloud_grid,
               c.cloud_encoder, c.cloud_width, c.encoder_seed, c.relay_hops, c.relay_pads,
               c.relay_hop_weights)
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
        if instruction not in self._flags:
            flags = torch.zeros(cloud.shape[0], 3)                                     # (P, 3)
            for j, c in enumerate(roles(instruction)):
                if c >= 0:
                    flags[c, j] = 1.0
            self._flags[instruction] = flags
        return torch.cat((cloud, self._flags[instruction]), dim=1)

    def step_features(self, e: Encoded, modality: str, instruction: str) -> Tensor:
        """A teacher step's features: modality ``modality`` of the encoded frame ``e``, a point
        cloud grounded in ``instruction`` and, with ``step_cloud="pooled"``, pooled to one
        token (the mean of its tokens, (1, F))."""
        f = _features(e, modality)
        if modality != "pointcloud":
            return f
        f = self.ground(f, instruction)
        return f.mean(0, keepdim=True) if self.cfg.step_cloud == "pooled" else f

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
            words = content_words(text) if self.cfg.instruction_words == "content" else text
            self._instr[text] = self.vocab.encode(words)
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
        """Target poses (B, 7) and robot states (B, 8) -> the simulator's delta actions (B, 7),
        by the expert's rule (:func:`.expert.pose_actions`)."""
        return pose_actions(poses, states, self.sim_config)

    # --- demos and examples --------------------------------------------------------------
    @property
    def data(self) -> TrainingData:
        """The training demos and their encoded frames (made once, lazily; deterministic given
        the config), shared by every task of this process with the same data and encoder
        fields, and kept on disk between processes (:mod:`.training_data`)."""
        if self._data is None:
            self._data = TrainingData.of(self, self._data_key)
        return self._data

    @property
    def demos(self) -> list[Demo]:
        """The training demos (:attr:`data`)."""
        return self.data.demos

    def _demo_encoded(self, d: int, t: int) -> Encoded:
        return self.data.encoded(self, d, t)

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
                          encoded=None, hops=None, targets=None, keep=None) -> Example:
        """The example of ``demo`` at reasoning time ``tau0``, decision time ``tau0 + delta``
        (clipped to the last action); see the module docstring. ``encoded(t)`` gives the
        :class:`Encoded` observation at step t (default: encode ``demo.scenes[t]``), ``hops``
        the demo's :meth:`hop_frames`, ``targets`` its :func:`pose_targets` (default: computed);
        ``keep(what, make)`` may return a kept ``make()`` (:meth:`.TrainingData.keeper`); with
        all four, ``demo`` may be a :class:`.training_data.DemoInfo`."""
        if not 0 <= tau0 < demo.T:
            raise ValueError(f"tau0 must be in [0, {demo.T}), got {tau0}")
        if encoded is None:
            def encoded(t):
                return self.encode(self.observe(demo.scenes[t], demo.seed))
        keep = keep or (lambda what, make: make())
        H, instr = self.cfg.action_horizon, demo.instruction
        tau = min(tau0 + delta, demo.T - 1)
        j = int(np.searchsorted(demo.keyframes, tau0, side="right"))     # first keyframe > tau0
        k = int(demo.keyframes[j])
        t_x = tau if self.cfg.observation == "decision" else tau0

        def chunk() -> Tensor:                                           # (H, 7) target poses
            poses = pose_targets(demo) if targets is None else targets   # (T, 7)
            c = poses[tau: tau + H]                                       # (<=H, 7)
            if len(c) < H:   # past the end: stay at the last pose
                c = np.concatenate([c, np.repeat(poses[-1:], H - len(c), 0)])
            return self.normalise(torch.from_numpy(np.ascontiguousarray(c)))

        # a relay's chain starts with one imagined keyframe per hop until the block is released
        imagine = demo.family == "relay" and tau0 < demo.keyframes[demo.keyframe_names.index("release")]

        def chain() -> list[Step]:
            steps, e_k = [], encoded(k)
            for e_h in ((self.hop_frames(demo) if hops is None else hops) if imagine else ()):
                steps += [Step(m, self.step_features(e_h, m, instr)) for m in self.cfg.hop_modalities]
            return steps + [Step(m, self.step_features(e_k, m, instr)) for m in self.cfg.step_order]

        meta = {"family": demo.family, "seed": demo.seed, "tau0": tau0, "tau": tau, "ratio": ratio,
                "keyframe": k, "keyframe_name": demo.keyframe_names[j], "hops": int(demo.hops)}
        return Example(list(keep(("x", t_x), lambda: self.inputs(encoded(t_x), instr))),
                       list(keep(("steps", k, imagine), chain)), Piece("action", keep(("y", tau), chunk)),
                       meta, output_context=[Piece("state", encoded(tau).state)])

    def batch(self, step: int, batch_size: int, seed: int) -> list[Example]:
        """Training batch number ``step``: a family per example by ``cfg.family_weights``,
        then a (demo, tau0) pair uniform over that family's demo steps (relays of at most
        :meth:`.TabletopTaskConfig.relay_hops_at` hops), a ratio from
        ``cfg.ratios`` and delta in [0, r); a pure function of (seed, step)."""
        data, scope = self.data, repr(self.cfg)
        demos = data.info
        rng = np.random.default_rng((TRAIN_STREAM, seed, step))
        h = self.cfg.relay_hops_at(step)
        pools = [data.family_rows(f, h) for f in range(len(data.by_family))]
        w = np.array(self.cfg.family_weights) * np.array([len(r) > 0 for r in pools])
        fams = rng.choice(len(w), size=batch_size, p=w / w.sum())                       # (B,)
        rows = data.pairs[[r[rng.integers(len(r))] for r in (pools[f] for f in fams)]]
        out = []
        for d, tau0 in rows.tolist():
            r = int(rng.choice(self.cfg.ratios))
            delta = int(rng.integers(r))
            out.append(self.example_from_demo(demos[d], tau0, r, delta,
                                              lambda t, d=d: self._demo_encoded(d, t),
                                              data.hops(self, d), data.targets(d), data.keeper(scope, d)))
        return out

    def sample(self, n: int, seed: int) -> list[Example]:
        """``n`` held-out examples (demos on held-out scenes, families in turn), the same for
        the same seed; for losses and latent-space analyses (rollouts: :meth:`evaluate`)."""
        rng = np.random.default_rng((EVAL_STREAM, seed))
        env = TabletopEnv(self.eval_sim_config)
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
        ``ode_steps=3``, ``diffusion_samples=2``: see the design notes (``l2`` / ``cosine``
        keep one draw, :func:`unildr_lab.runs.model_config`); ``diffusion_warmup`` and
        ``latent_temperature=0`` (inference: each thought block's ODE starts from the noise's
        mean, a sharper subgoal; chosen on validation scenes): see docs/tabletop.md."""
        hops = self.sim_config.relay_hops if "relay" in self.cfg.families else 0
        return dict(output="action", mot=True, action_dim=ACTION_DIM,
                    action_horizon=self.cfg.action_horizon, hidden_size=64, num_layers=3,
                    num_heads=4, d_latent=16, n_query=1,
                    max_blocks=hops * len(self.cfg.hop_modalities) + len(self.cfg.step_order),
                    max_answer_tokens=1,
                    max_target_tokens=max(8, self.cloud_encoder.n_tokens, self.image_encoder.n_tokens),
                    ode_steps=3, action_steps=10, flow_prediction="clean", action_prediction="clean",
                    diffusion_samples=2, diffusion_warmup=1 / 3, latent_temperature=0.0)

    def train_preset(self) -> dict:
        """TrainConfig fields of this toy, shared by every variant. 3000 steps: the relay-heavy
        mix leaves the look-up's plateau by then, and the whole ``reproduce`` needs the budget
        (docs/tabletop.md, run time)."""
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


__all__ = ["Tabletop"]
