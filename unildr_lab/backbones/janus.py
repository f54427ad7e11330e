"""``janus`` / ``janus-tiny``: the language model of Janus-Pro-1.5B as a kit backbone
(``docs/design.md#backbones``).

``JanusForConditionalGeneration`` (transformers 5.x) holds a SigLIP vision tower + aligner
(understanding), a VQ-VAE with generation heads (image generation), a ``LlamaModel``
(``model.model.language_model``) and a vocabulary head (``model.lm_head``).
:class:`JanusBackbone` keeps what the kit can use and drops the image-generation parts:

* the ``LlamaModel``, run under the kit's protocol (:mod:`.base`): explicit boolean masks,
  position ids, a KV cache, and a mixture of transformers (:mod:`.mot_janus`) with
  ``n_experts = 2``;
* ``image_encoder``: the frozen vision tower + aligner, ``pixel_values (B, 3, S, S) ->
  (B, N_img, D)``, the same as ``model.model.get_image_features(pixel_values).pooler_output``;
* ``embed_tokens`` / :meth:`embed_text` and ``lm_head`` / :meth:`lm_logits`: Janus's vocabulary
  (102 400 tokens), frozen by default.

How the kit uses the last two: ``runs.train`` on a Janus backbone initialises the kit's
word-level token embedding and LM head from ``embed_tokens`` / ``lm_head`` (each word's row is
the mean of the rows of its Janus tokens; :mod:`.janus_text`), so layouts and checkpoints stay
the kit's. ``image_encoder`` gives SigLIP tokens already in width D: ``runs.train`` / ``load_run``
hand it to a task that takes an image encoder (pointer-chase: its grid and image steps;
:mod:`.janus_images`); tabletop keeps its own frozen encoders.

Traps of transformers 5.27 this file guards against (tests: tests/backbones/test_janus.py):

* a 2-D ``attention_mask`` is taken for padding and gets a causal mask added: the mask is always
  passed 4-D, ``(B, 1, L, L_past + L)``, which ``create_causal_mask`` returns as is;
* ``eager`` attention *adds* the mask to the scores, so a boolean mask masks nothing:
  :func:`attention_bias` converts the kit's mask for the implementation in use at every call
  (bool for ``sdpa``, additive 0 / finfo.min for ``eager``, an error for anything else);
* training passes ``use_cache=False``; the past key values are passed as ``cache=`` (5.x name).

Two ways to build one (``build_janus_backbone``): ``janus-tiny`` (a tiny random ``JanusConfig``,
nothing downloaded, for tests and CI) and ``janus`` (``from_pretrained(cfg.janus_path,
local_files_only=True)``, offline).
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

# the kit never reaches the network (docs/design.md#what-counts-as-working)
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from torch import Tensor, nn  # noqa: E402
from transformers import DynamicCache, JanusConfig, JanusForConditionalGeneration  # noqa: E402

from ..mot import n_experts as mot_experts  # noqa: E402
from .base import BackboneError, KVCache, check_expert_ids, check_inputs, check_valid  # noqa: E402
from .mot_janus import mot_forward  # noqa: E402

MASKABLE = ("sdpa", "eager")     # attention implementations that take an arbitrary (L, L_k) mask


def tiny_janus_config(hidden_size: int = 32, num_layers: int = 2, num_heads: int = 4,
                      max_positions: int = 64, vocab_size: int = 64) -> JanusConfig:
    """A tiny Janus (text model of the given size, a 1-layer vision tower on 16 x 16 images,
    a minimal VQ-VAE that is built and dropped). Random weights, nothing downloaded."""
    if hidden_size % num_heads or (hidden_size // num_heads) % 2:
        raise BackboneError(f"hidden_size={hidden_size} must split into num_heads={num_heads} "
                            "heads of even width (RoPE)")
    text = dict(model_type="llama", hidden_size=hidden_size, num_hidden_layers=num_layers,
                num_attention_heads=num_heads, num_key_value_heads=num_heads,
                intermediate_size=int(2.75 * hidden_size), vocab_size=vocab_size,
                max_position_embeddings=max_positions, rms_norm_eps=1e-6,
                rope_parameters={"rope_type": "default", "rope_theta": 10000.0})
    vision = dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, image_size=16,
                  patch_size=8, num_image_tokens=4, mlp_ratio=2.0, projection_dim=hidden_size)
    vq = dict(embed_dim=4, num_embeddings=8, latent_channels=32, base_channels=32,
              channel_multiplier=[1, 1], num_res_blocks=1, num_hidden_layers=1,
              projection_dim=hidden_size, image_token_embed_dim=hidden_size)
    return JanusConfig(text_config=text, vision_config=vision, vq_config=vq,
                       tie_word_embeddings=False)


def attention_bias(mask: Tensor, implementation: str, dtype: torch.dtype) -> Tensor:
    """The kit's bool mask (B, L, L_k) as the 4-D mask ``implementation`` expects: (B, 1, L, L_k).

    ``sdpa`` takes the boolean mask (True = may read). ``eager`` adds its mask to the scores, so
    it gets 0 where a row may read and ``finfo(dtype).min`` elsewhere (a bool or 0/1 mask would
    mask nothing). Every kit mask has a True diagonal, so no row is empty.
    """
    if implementation == "sdpa":
        return mask[:, None]
    if implementation == "eager":
        bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
        return bias.masked_fill_(~mask, torch.finfo(dtype).min)[:, None]
    raise BackboneError(f"attention implementation {implementation!r} cannot take the kit's "
                        f"arbitrary masks; use one of {MASKABLE}")


class JanusImageEncoder(nn.Module):
    """Frozen SigLIP tower + aligner of Janus: pixel_values (B, 3, S, S) -> (B, N_img, D).

    Images must be preprocessed as Janus's image processor does; ``image_processor`` is that
    processor (transformers' own, see :mod:`.janus_images`). Given as a processor, as the local
    checkpoint folder whose ``preprocessor_config.json`` is read on first use (a run that never
    encodes an image does not need the file), or None: Janus-Pro's settings at the tower's image
    size (``janus-tiny``, a model built in memory).
    """

    def __init__(self, vision_model: nn.Module, aligner: nn.Module,
                 image_processor: object | str | os.PathLike | None = None):
        super().__init__()
        self.vision_model, self.aligner = vision_model, aligner
        self._image_processor = image_processor
        self.requires_grad_(False)
        self.eval()

    @property
    def image_processor(self):
        """The Janus image processor for this tower (built or read once, then kept)."""
        if self._image_processor is None or isinstance(self._image_processor, (str, os.PathLike)):
            from .janus_images import janus_image_processor
            self._image_processor = janus_image_processor(self.vision_model.config.image_size,
                                                          self._image_processor)
        return self._image_processor

    def train(self, mode: bool = True) -> JanusImageEncoder:
        return super().train(False)                      # frozen: always in eval mode

    @torch.no_grad()
    def forward(self, pixel_values: Tensor) -> Tensor:
        dtype = self.aligner.fc1.weight.dtype
        h = self.vision_model(pixel_values.to(dtype), return_dict=True).last_hidden_state  # (B, N, Dv)
        return self.aligner(h)                                                             # (B, N, D)


class JanusBackbone(nn.Module):
    """Janus's LlamaModel under the kit's backbone protocol (:mod:`unildr_lab.backbones.base`).

    janus: a ``JanusForConditionalGeneration``; its language model, vision tower, aligner and
    LM head are taken over (the image-generation parts are dropped). n_experts = 2 adds an
    action expert initialised as a copy of the language model's decoder layers and final
    norm (:mod:`.mot_janus`). max_positions: the longest sequence accepted (default: the
    model's ``max_position_embeddings``). Inputs are cast to the weights' dtype and outputs
    back to the input dtype, so the kit's float32 modules can sit around a bf16 backbone.
    image_processor: how the vision tower's images are preprocessed (see JanusImageEncoder;
    default: Janus-Pro's settings at the tower's image size).
    """

    def __init__(self, janus: JanusForConditionalGeneration, n_experts: int = 1,
                 max_positions: int | None = None, image_processor: object | str | os.PathLike | None = None):
        super().__init__()
        if n_experts not in (1, 2):
            raise BackboneError(f"n_experts must be 1 or 2 (reasoning, action), got {n_experts!r}")
        text = janus.config.text_config
        limit = text.max_position_embeddings
        if max_positions is not None and max_positions > limit:
            raise BackboneError(f"max_positions={max_positions} is longer than the Janus model "
                                f"allows (max_position_embeddings={limit})")
        self.hidden_size = text.hidden_size
        self.max_positions = max_positions or limit
        self.n_experts = n_experts
        self.vocab_size = text.vocab_size
        self.language_model = janus.model.language_model                 # LlamaModel
        self.lm_head = janus.lm_head                                     # D -> vocab
        self.image_encoder = JanusImageEncoder(janus.model.vision_model, janus.model.aligner,
                                               image_processor)
        if n_experts == 2:
            self.action_layers = copy.deepcopy(self.language_model.layers)
            self.action_norm = copy.deepcopy(self.language_model.norm)
        if self.lm_head.weight is self.embed_tokens.weight:
            # a tied head would make the kit's safetensors checkpoints fail (shared tensors)
            self.lm_head.weight = nn.Parameter(self.lm_head.weight.detach().clone())
        self.embed_tokens.requires_grad_(False)          # read once, to initialise the kit's rows
        self.lm_head.requires_grad_(False)

    # --- Janus's vocabulary and images -----------------------------------------------------
    @property
    def embed_tokens(self) -> nn.Embedding:
        return self.language_model.embed_tokens

    def embed_text(self, ids: Tensor) -> Tensor:
        """Janus token ids (...,) -> input embeddings (..., D)."""
        return self.embed_tokens(ids)

    def lm_logits(self, hidden: Tensor) -> Tensor:
        """Final hidden states (..., D), as :meth:`forward` returns them -> logits (..., vocab)."""
        return self.lm_head(hidden.to(self.lm_head.weight.dtype))

    def image_features(self, pixel_values: Tensor) -> Tensor:
        """Aligned image features (B, N_img, D) of the frozen vision tower; see JanusImageEncoder."""
        return self.image_encoder(pixel_values)

    # --- attention -------------------------------------------------------------------------
    @property
    def attn_implementation(self) -> str:
        return self.language_model.config._attn_implementation

    def set_attn_implementation(self, name: str) -> None:
        if name not in MASKABLE:
            raise BackboneError(f"attention implementation must be one of {MASKABLE}, got {name!r}")
        self.language_model.set_attn_implementation(name)

    @property
    def dtype(self) -> torch.dtype:
        return self.language_model.norm.weight.dtype

    # --- the protocol ----------------------------------------------------------------------
    def new_cache(self) -> KVCache:
        return KVCache()

    def forward(self, inputs_embeds: Tensor, attn_mask: Tensor, position_ids: Tensor | None = None,
                expert_ids: Tensor | None = None, cache: KVCache | None = None,
                update_cache: bool = True, valid: Tensor | None = None) -> Tensor:
        """Final-normed hidden states (B, L, D); see :mod:`unildr_lab.backbones.base`. ``valid``
        is checked and otherwise unused: every row is computed.

        With ``cache`` the mask covers ``[cached; new]`` keys; ``update_cache=False`` reads the
        cache and leaves it as it was (the sampler's ODE steps)."""
        past = cache.length if cache is not None else 0
        mask, positions = check_inputs(inputs_embeds, attn_mask, self.hidden_size,
                                       self.max_positions, position_ids, past)
        B, L, _ = inputs_embeds.shape
        expert_ids = check_expert_ids(expert_ids, B, L, self.n_experts)
        check_valid(valid, B, L)
        x = inputs_embeds.to(self.dtype)
        bias = attention_bias(mask, self.attn_implementation, self.dtype)  # (B, 1, L, past + L)
        layers = cache.layers if cache is not None else []
        if self.n_experts == 1:
            h, new = self._llama(x, bias, positions, layers, cache is not None)
        else:
            experts = [(self.language_model.layers, self.language_model.norm),
                       (self.action_layers, self.action_norm)]
            h, new = mot_forward(experts, self.language_model.rotary_emb, x, bias, positions,
                                 expert_ids, layers, self.attn_implementation)
        if cache is not None and update_cache:
            cache.layers = new
        return h.to(inputs_embeds.dtype)

    def _llama(self, x: Tensor, bias: Tensor, positions: Tensor, past: list[tuple[Tensor, Tensor]],
               cached: bool) -> tuple[Tensor, list[tuple[Tensor, Tensor]]]:
        """One expert: ``LlamaModel.forward`` itself. The kit's KVCache is handed over as a fresh
        DynamicCache, which grows by concatenation (new tensors), so the kit's tensors are
        never written to and ``update_cache=False`` needs no undo."""
        dyn = (DynamicCache(ddp_cache_data=past) if past else DynamicCache()) if cached else None
        out = self.language_model(inputs_embeds=x, attention_mask=bias, position_ids=positions,
                                  cache=dyn, use_cache=False)
        new = [(layer.keys, layer.values) for layer in dyn.layers] if cached else []
        return out.last_hidden_state, new


# --- construction ------------------------------------------------------------------------------

def janus_checkpoint_fields(path: str | os.PathLike) -> dict:
    """The ``UniLaDiRConfig`` fields a Janus checkpoint fixes: hidden_size, num_layers,
    num_heads, max_positions (read from its config.json, no weights loaded)."""
    text = _read_janus_config(Path(path)).text_config
    return dict(hidden_size=text.hidden_size, num_layers=text.num_hidden_layers,
                num_heads=text.num_attention_heads, max_positions=text.max_position_embeddings)


def _read_janus_config(path: Path) -> JanusConfig:
    if not path.is_dir():
        raise FileNotFoundError(f"janus_path {str(path)!r} does not exist or is not a folder; "
                                "it must be a local Janus-Pro checkpoint (config.json + *.safetensors)")
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"janus_path {str(path)!r} has no config.json: not a Janus checkpoint")
    try:
        model_type = json.loads(cfg_file.read_text()).get("model_type")
    except json.JSONDecodeError as err:
        raise BackboneError(f"{cfg_file} is not valid JSON: {err}") from None
    if model_type != "janus":
        raise BackboneError(f"janus_path {str(path)!r} holds a {model_type!r} checkpoint, "
                            "not a Janus one (config.json model_type 'janus')")
    return JanusConfig.from_pretrained(str(path), local_files_only=True)


def load_janus(path: str | os.PathLike, attn_implementation: str = "sdpa",
               dtype: torch.dtype | str | None = "auto") -> JanusForConditionalGeneration:
    """``JanusForConditionalGeneration`` from a local folder, offline; errors name the path."""
    path = Path(path)
    _read_janus_config(path)
    try:
        return JanusForConditionalGeneration.from_pretrained(
            str(path), local_files_only=True, use_safetensors=True,     # never a pickled .bin
            attn_implementation=attn_implementation, dtype=dtype)
    except OSError as err:
        raise BackboneError(f"could not load Janus weights from {str(path)!r}: {err}") from None


def build_janus_backbone(cfg, attn_implementation: str = "sdpa",
                         dtype: torch.dtype | str | None = "auto") -> JanusBackbone:
    """The backbone of a ``UniLaDiRConfig`` with ``backbone`` 'janus-tiny' or 'janus'.

    janus-tiny: :func:`tiny_janus_config` at ``cfg.hidden_size / num_layers / num_heads /
    max_positions / vocab_size``, random weights from torch's global RNG (deterministic under
    ``torch.manual_seed``). janus: the checkpoint at ``cfg.janus_path``; ``cfg.hidden_size``,
    ``num_layers`` and ``num_heads`` must equal the checkpoint's (:func:`janus_checkpoint_fields`),
    and ``cfg.max_positions`` may not exceed its ``max_position_embeddings``.

    Image preprocessing (:mod:`.janus_images`): janus-tiny uses Janus-Pro's image processor
    settings at the tiny tower's image size; janus reads the folder's ``preprocessor_config.json``
    (offline) when the first image is encoded.
    """
    if attn_implementation not in MASKABLE:
        raise BackboneError(f"attn_implementation must be one of {MASKABLE}, got {attn_implementation!r}")
    n_experts = mot_experts(cfg)
    if cfg.backbone == "janus-tiny":
        jcfg = tiny_janus_config(cfg.hidden_size, cfg.num_layers, cfg.num_heads,
                                 cfg.max_positions, cfg.vocab_size)
        model = JanusForConditionalGeneration._from_config(jcfg, attn_implementation=attn_implementation)
        return JanusBackbone(model, n_experts, cfg.max_positions)
    if cfg.backbone != "janus":
        raise BackboneError(f"build_janus_backbone builds 'janus-tiny' or 'janus', not {cfg.backbone!r}")
    if not cfg.janus_path:
        raise BackboneError("backbone='janus' needs janus_path: a local folder holding a Janus-Pro "
                            "checkpoint (config.json + *.safetensors); nothing is downloaded")
    fields = janus_checkpoint_fields(cfg.janus_path)
    for name in ("hidden_size", "num_layers", "num_heads"):
        if getattr(cfg, name) != fields[name]:
            raise BackboneError(
                f"UniLaDiRConfig.{name}={getattr(cfg, name)} but the Janus checkpoint at "
                f"{cfg.janus_path!r} has {name}={fields[name]}; set hidden_size={fields['hidden_size']}, "
                f"num_layers={fields['num_layers']}, num_heads={fields['num_heads']} "
                "(janus_checkpoint_fields(path) gives them)")
    model = load_janus(cfg.janus_path, attn_implementation, dtype)
    return JanusBackbone(model, n_experts, cfg.max_positions, image_processor=Path(cfg.janus_path))
