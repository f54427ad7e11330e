"""``UniLaDiRConfig``: one validated dataclass for the whole model (STYLE rule 3).

Defaults follow the paper (Section 3, App. B.2, Table 9): four thought tokens per block,
``lambda_y = 2``, ``lambda = 5``, flow matching with one sampled trajectory per block and no
guidance, a 10-step flow-matching action head. Toy presets override the widths.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

from .chain import CONTINUOUS, MODALITIES
from .flow import METHODS

BACKBONES = ("tiny", "janus-tiny", "janus")
ENCODINGS = ("unified", "separate")
LATENT_TARGETS = ("cont", "recon", "frozen")
GENERATORS = ("flow", "l2", "cosine")
FLOW_PREDICTIONS = ("velocity", "clean")
SCHEDULES = ("joint", "separate-stage")
OUTPUTS = ("text", "action")
ODE_METHODS = METHODS                 # the solvers of flow.integrate, defined there


@dataclass
class UniLaDiRConfig:
    # backbone (tiny: the kit's transformer; janus*: see backbones/janus.py)
    backbone: str = "tiny"
    hidden_size: int = 128
    num_layers: int = 4
    num_heads: int = 4
    max_positions: int = 1024
    janus_path: str | None = None
    # inputs and outputs
    vocab_size: int = 64
    feature_dims: dict[str, int] = field(default_factory=dict)   # F_m for continuous modalities
    output: str = "text"              # "text" (answer tokens) or "action" (7-D action chunks)
    action_dim: int = 7
    action_horizon: int = 4
    max_answer_tokens: int = 16
    max_target_tokens: int = 64       # longest continuous target stream (learned placeholders)
    # thought blocks (docs/design.md#conventions)
    n_query: int = 4                  # thought tokens per block (paper: 4)
    d_latent: int = 512               # width of a thought token (paper: 512)
    latent_norm: bool = True          # z* = LayerNorm(W_out h): unit-scale tokens for the flow
    latent_noise: float = 0.0         # training only: std of noise on z* where pass 2 reads it
    predicted_chain: float = 0.0      # training only: fraction of examples whose pass 2 reads the
                                      # generator's own estimates sg(z_hat) instead of z* (model.loss)
    max_blocks: int = 8
    # the method and its ablations (docs/design.md#variants); each field selects a small strategy
    reasoning: bool = True            # False = the `direct` baseline (K = 0)
    encoding: str = "unified"
    unified_modalities: tuple[str, ...] | None = None   # None = every modality (with "unified")
    latent_target: str = "cont"
    generator: str = "flow"
    flow_prediction: str = "velocity"   # thought-block flow head: the velocity or the clean block
    diffusion_samples: int = 1        # training only: noisy draws of every block per diffusion pass
                                      # (flow only; masks.diffusion_mask(samples=); 1 = one draw per block)
    action_prediction: str = "velocity"  # action flow head: the velocity or the clean chunk (generators.py)
    schedule: str = "joint"
    target_refresh: int = 0           # joint only: diffusion targets from an encoder snapshot taken
                                      # every this many steps (0: the live encoder, the paper's)
    diffusion_warmup: float = 0.0     # share of the training steps, from the first, trained without
                                      # the diffusion loss (0: the paper's; runs.method_loss; within
                                      # separate-stage's first half, or without reasoning: no change)
    mot: bool = False                 # mixture of transformers: reasoning + action expert (mot.py)
    # losses (paper: lambda_y = 2, lambda = 5)
    lambda_y: float = 2.0
    lambda_diff: float = 5.0
    lambda_stop: float = 1.0
    # inference (paper: one trajectory per block, no CFG)
    ode_steps: int = 10
    ode_method: str = "euler"
    latent_temperature: float = 1.0   # inference only: the thought blocks' ODE starts from T * noise
    action_steps: int = 10
    action_temperature: float = 1.0   # inference only: the action head's ODE starts from T * noise

    def __post_init__(self):
        def one_of(name, allowed):
            v = getattr(self, name)
            if v not in allowed:
                raise ValueError(f"UniLaDiRConfig.{name} must be one of {allowed}, got {v!r}")

        one_of("backbone", BACKBONES)
        one_of("encoding", ENCODINGS)
        one_of("latent_target", LATENT_TARGETS)
        one_of("generator", GENERATORS)
        one_of("flow_prediction", FLOW_PREDICTIONS)
        one_of("action_prediction", FLOW_PREDICTIONS)
        one_of("schedule", SCHEDULES)
        one_of("output", OUTPUTS)
        one_of("ode_method", ODE_METHODS)
        for name in ("hidden_size", "num_layers", "num_heads", "max_positions", "vocab_size",
                     "action_dim", "action_horizon", "max_answer_tokens", "max_target_tokens",
                     "n_query", "d_latent", "max_blocks", "ode_steps", "action_steps",
                     "diffusion_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"UniLaDiRConfig.{name} must be a positive integer, got {v!r}")
        for name in ("lambda_y", "lambda_diff", "lambda_stop", "latent_noise", "latent_temperature",
                     "action_temperature"):
            if getattr(self, name) < 0:
                raise ValueError(f"UniLaDiRConfig.{name} must be >= 0")
        if isinstance(self.target_refresh, bool) or not isinstance(self.target_refresh, int) \
                or self.target_refresh < 0:
            raise ValueError(f"UniLaDiRConfig.target_refresh must be an int >= 0, "
                             f"got {self.target_refresh!r}")
        if self.target_refresh and (self.schedule != "joint" or not self.reasoning):
            raise ValueError("UniLaDiRConfig.target_refresh needs schedule='joint' and reasoning=True "
                             "(separate-stage fixes its targets once; without reasoning there are none)")
        if isinstance(self.diffusion_warmup, bool) or not isinstance(self.diffusion_warmup, (int, float)) \
                or not 0 <= self.diffusion_warmup < 1:
            raise ValueError(f"UniLaDiRConfig.diffusion_warmup must be a share of the steps in [0, 1), "
                             f"got {self.diffusion_warmup!r}")
        if self.diffusion_samples > 1 and self.generator != "flow":
            raise ValueError(f"UniLaDiRConfig.diffusion_samples={self.diffusion_samples} needs the flow "
                             f"generator: {self.generator} draws no noise, every copy would be the same")
        if not 0 <= self.predicted_chain <= 1:
            raise ValueError(f"UniLaDiRConfig.predicted_chain must be in [0, 1], got {self.predicted_chain}")
        for m, width in self.feature_dims.items():
            if m not in CONTINUOUS:
                raise ValueError(f"feature_dims has unknown continuous modality {m!r} "
                                 f"(allowed: {CONTINUOUS})")
            if not isinstance(width, int) or width < 1:
                raise ValueError(f"feature_dims[{m!r}] must be a positive integer, got {width!r}")
        if self.unified_modalities is not None:
            self.unified_modalities = tuple(self.unified_modalities)
            for m in self.unified_modalities:
                if m not in MODALITIES:
                    raise ValueError(f"unified_modalities has unknown modality {m!r}")
        if self.latent_target == "frozen" and self.encoding != "separate":
            raise ValueError("latent_target='frozen' is the frozen-separate control: "
                             "it needs encoding='separate'")

    # -- derived --------------------------------------------------------------------------
    @property
    def modalities(self) -> tuple[str, ...]:
        return ("text", *[m for m in CONTINUOUS if m in self.feature_dims])

    def encoder_group(self, modality: str) -> str:
        """Name of the encoder path a teacher modality goes through ('unified' or the modality)."""
        if self.encoding == "separate":
            return modality
        if self.unified_modalities is None or modality in self.unified_modalities:
            return "unified"
        return modality

    # -- (de)serialisation: plain JSON, never code ----------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        if d["unified_modalities"] is not None:
            d["unified_modalities"] = list(d["unified_modalities"])
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> UniLaDiRConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"config has unknown fields {unknown}")
        return cls(**d)
