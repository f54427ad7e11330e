"""The ``janus-tiny`` backbone (a tiny random JanusConfig): the protocol, the leak test of
docs/design.md#what-counts-as-working under sdpa and eager attention, the KV cache, the mixture of
transformers, the frozen image encoder and vocabulary, loading from a local folder, and UniLaDiR
end to end on it."""

from __future__ import annotations

import math
import random

import pytest
import torch

pytest.importorskip("transformers")

from unildr_lab import UniLaDiR, UniLaDiRConfig  # noqa: E402
from unildr_lab import masks as M  # noqa: E402
from unildr_lab.backbones import BackboneError, build_backbone  # noqa: E402
from unildr_lab.backbones.janus import (  # noqa: E402
    JanusBackbone,
    attention_bias,
    janus_checkpoint_fields,
    tiny_janus_config,
)
from unildr_lab.chain import Example, Piece, Step  # noqa: E402
from unildr_lab.leakcheck import leak_check  # noqa: E402

D = 32
IMPLS = ["sdpa", "eager"]
BASE = dict(backbone="janus-tiny", hidden_size=D, num_layers=2, num_heads=4, max_positions=64,
            vocab_size=24, d_latent=16, feature_dims={"image": 6}, max_blocks=4, max_answer_tokens=3)


def config(**kw) -> UniLaDiRConfig:
    return UniLaDiRConfig(**{**BASE, **kw})


def backbone(n_experts: int = 1, impl: str = "sdpa", perturb_action: bool = True) -> JanusBackbone:
    """A janus-tiny backbone; the action expert starts as a copy of the reasoning expert, so it
    is perturbed here to make routing visible."""
    torch.manual_seed(0)
    net = build_backbone(config(mot=n_experts == 2))
    net.set_attn_implementation(impl)
    if n_experts == 2 and perturb_action:
        with torch.no_grad():
            for p in [*net.action_layers.parameters(), *net.action_norm.parameters()]:
                p.add_(0.1 * torch.randn_like(p))
    return net.eval()


# --- construction and protocol ------------------------------------------------------------------

def test_protocol_attributes_and_shapes():
    net = backbone()
    assert (net.hidden_size, net.max_positions, net.n_experts) == (D, 64, 1)
    assert net.attn_implementation == "sdpa"
    assert backbone(2).n_experts == 2
    mask = torch.tril(torch.ones(5, 5, dtype=torch.bool))
    x = torch.randn(3, 5, D)
    with torch.no_grad():
        h = net(x, mask)
        assert h.shape == (3, 5, D) and h.dtype == torch.float32
        torch.testing.assert_close(net(x, mask[None].expand(3, -1, -1)), h, rtol=0, atol=0)
        pos = torch.arange(5)
        torch.testing.assert_close(net(x, mask, pos[None].expand(3, -1)), h, rtol=0, atol=0)


def test_tiny_is_deterministic_and_sized_by_the_config():
    torch.manual_seed(3)
    a = build_backbone(config(hidden_size=48, num_layers=3, num_heads=6))
    torch.manual_seed(3)
    b = build_backbone(config(hidden_size=48, num_layers=3, num_heads=6))
    assert a.hidden_size == 48 and len(a.language_model.layers) == 3
    assert a.language_model.config.num_attention_heads == 6
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_bad_inputs():
    net = backbone()
    x = torch.randn(2, 4, D)
    ok = torch.tril(torch.ones(4, 4, dtype=torch.bool))
    with pytest.raises(BackboneError, match="torch.bool"):
        net(x, ok.float())
    with pytest.raises(BackboneError, match="width 31"):
        net(torch.randn(2, 4, D - 1), ok)
    with pytest.raises(BackboneError, match="max_positions=64"):
        net(x, ok, position_ids=torch.tensor([0, 1, 2, 64]))
    with pytest.raises(BackboneError, match="expert_ids"):
        backbone(2)(x, ok, expert_ids=torch.tensor([0, 1, 2, 0]))
    with pytest.raises(BackboneError, match="one of"):
        net.set_attn_implementation("flash_attention_2")
    with pytest.raises(BackboneError, match="heads of even width"):
        tiny_janus_config(hidden_size=30, num_heads=4)


# --- masks: the traps and the leak test ---------------------------------------------------------

def test_attention_bias_per_implementation():
    mask = torch.tensor([[True, False], [True, True]])[None]
    assert attention_bias(mask, "sdpa", torch.float32).dtype == torch.bool
    bias = attention_bias(mask, "eager", torch.bfloat16)
    assert bias.shape == (1, 1, 2, 2) and bias.dtype == torch.bfloat16
    assert bias[0, 0, 0, 1] == torch.finfo(torch.bfloat16).min and bias[0, 0, 1].eq(0).all()
    with pytest.raises(BackboneError, match="cannot take"):
        attention_bias(mask, "flash_attention_2", torch.float32)


def test_the_eager_bool_trap_is_real_and_guarded():
    """Raw LlamaModel + eager + a boolean 4-D mask: the mask is added to the scores and masks
    nothing, so a future token leaks into row 0. The backbone converts it and does not leak."""
    net = backbone(impl="eager")
    L = 4
    mask = torch.tril(torch.ones(L, L, dtype=torch.bool))
    x = torch.randn(1, L, D)
    x2 = x.clone()
    x2[0, -1] += 1.0
    raw = net.language_model
    with torch.no_grad():
        kw = dict(attention_mask=mask[None, None], use_cache=False)
        a = raw(inputs_embeds=x, **kw).last_hidden_state
        b = raw(inputs_embeds=x2, **kw).last_hidden_state
        assert not torch.equal(a[0, 0], b[0, 0])                     # the trap
        assert torch.equal(net(x, mask)[0, 0], net(x2, mask)[0, 0])  # guarded


@pytest.mark.parametrize("n_experts", [1, 2])
def test_sdpa_equals_eager(n_experts):
    mask, _ = M.diffusion_mask(3, 2, 2)
    x = torch.randn(2, mask.shape[0], D)
    ids = torch.randint(0, n_experts, (2, mask.shape[0]))
    with torch.no_grad():
        a = backbone(n_experts, "sdpa")(x, mask, expert_ids=ids)
        b = backbone(n_experts, "eager")(x, mask, expert_ids=ids)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def random_layout(kind: str, rng: random.Random):
    n = lambda: rng.randint(1, 3)          # noqa: E731
    Q, K = rng.randint(1, 3), rng.randint(1, 3)
    if kind == "encoding":
        return M.latent_encoding_mask([n() for _ in range(K)], Q)
    if kind == "diffusion":
        return M.diffusion_mask(n(), Q, K)
    return M.continuation_mask(n(), Q, K, [n() for _ in range(K - 1)],
                               [rng.random() < 0.5 for _ in range(K - 1)], n(), rng.random() < 0.5)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("n_experts", [1, 2])
@pytest.mark.parametrize("kind", ["encoding", "continuation", "diffusion"])
def test_leak(kind, n_experts, impl):
    """Perturbing a position a row cannot reach leaves that row bit-identical; perturbing one it
    reads directly changes it; nothing crosses examples or leaves padding (two layouts, one batch)."""
    rng = random.Random(f"{kind}-{n_experts}")
    layouts = [random_layout(kind, rng), random_layout(kind, rng)]
    mask, valid = M.pad_masks([m for m, _ in layouts])                          # (2, L, L), (2, L)
    B, L = valid.shape
    pos = torch.zeros(B, L, dtype=torch.long)
    for b, (_, segs) in enumerate(layouts):
        pos[b, : segs[-1].stop] = M.inference_positions(segs)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, L, D, generator=g)
    experts = torch.randint(0, n_experts, (B, L), generator=g) if n_experts > 1 else None
    net = backbone(n_experts, impl)
    with torch.no_grad():
        base = net(x, mask, pos, experts)
        for b in range(B):
            reach = M.reachable(mask[b])
            for j in range(L):
                x2 = x.clone()
                x2[b, j] += 3.0 * torch.randn(D, generator=g)
                out = net(x2, mask, pos, experts)
                assert torch.equal(out[1 - b], base[1 - b]), "a perturbation crossed examples"
                same = (out[b] == base[b]).all(-1)                              # (L,)
                for i in range(L):
                    if not reach[i, j]:
                        assert same[i], f"{kind}/{impl}: row {i} changed when unreachable {j} did"
                    elif mask[b, i, j]:
                        assert not same[i], f"{kind}/{impl}: row {i} ignored column {j} it reads"


@pytest.mark.parametrize("impl", IMPLS)
def test_leak_check_report(impl):
    """The live leak check of notebook 02 passes on the Janus backbone."""
    mask, segs = M.continuation_mask(2, 2, 3, [2, 1], [True, False], 2, True)
    report = leak_check(backbone(impl=impl), mask, M.inference_positions(segs))
    assert report.ok, (report.leaks, report.blind)


# --- KV cache -----------------------------------------------------------------------------------

@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("n_experts", [1, 2])
@pytest.mark.parametrize("cuts", [[3], [3, 9], [3, 5, 7, 9]])
def test_cache_equals_full_pass(n_experts, impl, cuts):
    mask, _ = M.prefix_mask(3, 2, 3, 3, True)               # x (3) | z1 z2 z3 (2 each) | y (3)
    L = mask.shape[0]
    net = backbone(n_experts, impl)
    x = torch.randn(2, L, D)
    experts = torch.randint(0, n_experts, (2, L))
    with torch.no_grad():
        full = net(x, mask, expert_ids=experts)
        cache = net.new_cache()
        parts, lo = [], 0
        for hi in [*cuts, L]:
            parts.append(net(x[:, lo:hi], mask[lo:hi, :hi], expert_ids=experts[:, lo:hi], cache=cache))
            assert cache.length == hi
            lo = hi
    torch.testing.assert_close(torch.cat(parts, dim=1), full, rtol=0, atol=1e-5)


@pytest.mark.parametrize("n_experts", [1, 2])
def test_update_cache_false_leaves_the_cache(n_experts):
    mask, _ = M.prefix_mask(3, 2, 3, 3, True)
    net = backbone(n_experts)
    x = torch.randn(1, mask.shape[0], D)
    ids = torch.randint(0, n_experts, (1, mask.shape[0]))
    with torch.no_grad():
        cache = net.new_cache()
        net(x[:, :5], mask[:5, :5], expert_ids=ids[:, :5], cache=cache)
        before = [(k.clone(), v.clone()) for k, v in cache.layers]
        a = net(x[:, 5:7], mask[5:7, :7], expert_ids=ids[:, 5:7], cache=cache, update_cache=False)
        assert cache.length == 5
        for (k0, v0), (k1, v1) in zip(before, cache.layers, strict=True):
            assert torch.equal(k0, k1) and torch.equal(v0, v1)
        b = net(x[:, 5:7], mask[5:7, :7], expert_ids=ids[:, 5:7], cache=cache, update_cache=False)
        c = net(x[:, 5:7], mask[5:7, :7], expert_ids=ids[:, 5:7], cache=cache)
        assert cache.length == 7
        for (k0, v0), (k1, v1) in zip(before, cache.layers, strict=True):
            assert torch.equal(k0, k1[:, :, :5]) and torch.equal(v0, v1[:, :, :5])
    assert torch.equal(a, b) and torch.equal(a, c)


# --- mixture of transformers --------------------------------------------------------------------

@pytest.mark.parametrize("impl", IMPLS)
def test_mot_with_one_expert_is_the_llama_model(impl):
    """Before training the action expert is a copy; with every token on either expert the MoT
    layers compute exactly what LlamaModel.forward computes."""
    mot, one = backbone(2, impl, perturb_action=False), backbone(1, impl)
    mask, _ = M.diffusion_mask(2, 2, 2)
    x = torch.randn(2, mask.shape[0], D)
    with torch.no_grad():
        ref = one(x, mask)
        for ids in (None, torch.zeros(mask.shape[0], dtype=torch.long),
                    torch.randint(0, 2, (2, mask.shape[0]))):
            torch.testing.assert_close(mot(x, mask, expert_ids=ids), ref, rtol=0, atol=1e-6)


def test_experts_have_their_own_weights():
    net = backbone(2)
    mask = torch.tril(torch.ones(5, 5, dtype=torch.bool))
    x = torch.randn(1, 5, D)
    with torch.no_grad():
        a = net(x, mask, expert_ids=torch.zeros(5, dtype=torch.long))
        b = net(x, mask, expert_ids=torch.tensor([0, 0, 0, 0, 1]))
        c = net(x, mask)                                      # no ids: everything on expert 0
    assert torch.equal(a[:, :4], b[:, :4])                    # shared attention, causal: 0..3 unchanged
    assert not torch.allclose(a[:, 4], b[:, 4])
    assert torch.equal(a, c)
    q0, q1 = (layers[0].self_attn.q_proj.weight for layers in (net.language_model.layers, net.action_layers))
    assert q0 is not q1


def test_gradients_reach_only_the_experts_used():
    net = backbone(2).train()
    mask = torch.tril(torch.ones(6, 6, dtype=torch.bool))
    x = torch.randn(2, 6, D)
    net(x, mask, expert_ids=torch.zeros(6, dtype=torch.long)).pow(2).sum().backward()
    assert all(p.grad is None for p in net.action_layers.parameters())
    net.zero_grad()
    net(x, mask, expert_ids=torch.tensor([0, 0, 0, 1, 1, 1])).pow(2).sum().backward()
    for layers in (net.action_layers, net.language_model.layers):
        w = layers[0].mlp.down_proj.weight
        assert w.grad is not None and float(w.grad.abs().sum()) > 0


# --- image encoder and vocabulary ---------------------------------------------------------------

def test_image_encoder_is_janus_get_image_features_and_frozen():
    from transformers import JanusForConditionalGeneration

    torch.manual_seed(0)
    janus = JanusForConditionalGeneration._from_config(tiny_janus_config(D), attn_implementation="sdpa")
    px = torch.randn(2, 3, 16, 16)
    with torch.no_grad():
        ref = janus.model.get_image_features(px).pooler_output                   # (2, 4, D)
    net = JanusBackbone(janus)
    feats = net.image_features(px)
    assert feats.shape == (2, 4, D) and torch.equal(feats, ref)
    assert not feats.requires_grad
    assert all(not p.requires_grad for p in net.image_encoder.parameters())
    net.train()
    assert not net.image_encoder.training


def test_vocabulary_embeddings_and_head():
    net = backbone()
    ids = torch.tensor([[1, 5, 23]])
    assert net.vocab_size == 24
    emb = net.embed_text(ids)                                                     # (1, 3, D)
    assert emb.shape == (1, 3, D)
    with torch.no_grad():
        h = net(emb, torch.tril(torch.ones(3, 3, dtype=torch.bool)))
        logits = net.lm_logits(h)
    assert logits.shape == (1, 3, 24)
    torch.testing.assert_close(logits, h @ net.lm_head.weight.T)
    assert not net.embed_tokens.weight.requires_grad and not net.lm_head.weight.requires_grad


def test_kit_checkpoint_round_trip(tmp_path):
    """save_model / load_state of a UniLaDiR on janus-tiny, also when Janus ties its head."""
    from transformers import JanusForConditionalGeneration

    from unildr_lab.checkpoint import load_state, save_model

    torch.manual_seed(0)
    model = UniLaDiR(config())
    save_model(tmp_path, model)
    torch.manual_seed(1)
    other = UniLaDiR(config())
    load_state(other, tmp_path)
    a, b = model.state_dict(), other.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    jcfg = tiny_janus_config(D)
    jcfg.tie_word_embeddings = True
    janus = JanusForConditionalGeneration._from_config(jcfg, attn_implementation="sdpa")
    assert janus.lm_head.weight is janus.model.language_model.embed_tokens.weight
    tied = JanusBackbone(janus)
    assert torch.equal(tied.lm_head.weight, tied.embed_tokens.weight)
    save_model(tmp_path / "tied", UniLaDiR(config(), backbone=tied))


# --- loading real weights (from a local folder) -------------------------------------------------

def test_janus_path_errors(tmp_path):
    with pytest.raises(BackboneError, match="needs janus_path"):
        build_backbone(config(backbone="janus"))
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        build_backbone(config(backbone="janus", janus_path=str(missing)))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        build_backbone(config(backbone="janus", janus_path=str(tmp_path / "empty")))
    other = tmp_path / "llama"
    other.mkdir()
    (other / "config.json").write_text('{"model_type": "llama"}')
    with pytest.raises(BackboneError, match="'llama' checkpoint, not a Janus"):
        build_backbone(config(backbone="janus", janus_path=str(other)))
    cfg_only = tmp_path / "cfg"
    tiny_janus_config(D).save_pretrained(cfg_only)
    with pytest.raises(BackboneError, match="hidden_size=48 but the Janus checkpoint"):
        build_backbone(config(backbone="janus", janus_path=str(cfg_only), hidden_size=48, num_heads=4))
    with pytest.raises(BackboneError, match="could not load Janus weights"):
        build_backbone(config(backbone="janus", janus_path=str(cfg_only)))


def test_load_from_a_local_folder(tmp_path):
    """save_pretrained a tiny Janus, load it back as backbone='janus': same outputs."""
    from transformers import JanusForConditionalGeneration

    torch.manual_seed(0)
    janus = JanusForConditionalGeneration._from_config(tiny_janus_config(D), attn_implementation="sdpa")
    janus.save_pretrained(tmp_path)
    ref = JanusBackbone(janus).eval()
    assert janus_checkpoint_fields(tmp_path) == dict(hidden_size=D, num_layers=2, num_heads=4,
                                                     max_positions=64)
    net = build_backbone(config(backbone="janus", janus_path=str(tmp_path))).eval()
    mask, _ = M.diffusion_mask(2, 2, 2)
    x = torch.randn(1, mask.shape[0], D)
    with torch.no_grad():
        assert torch.equal(net(x, mask), ref(x, mask))
    with pytest.raises(BackboneError, match="max_position_embeddings=64"):
        build_backbone(config(backbone="janus", janus_path=str(tmp_path), max_positions=128))


# --- UniLaDiR on janus-tiny ---------------------------------------------------------------------

def chain_data() -> list[Example]:
    """6 examples, K = 1..3 mixed text/image steps, the answer a function of the example."""
    g = torch.Generator().manual_seed(1)
    data = []
    for n in range(6):
        K = 1 + n % 3
        steps = [Step("text", torch.tensor([10 + i, 14 + n % 4])) if (n + i) % 2 == 0
                 else Step("image", torch.randn(2, 6, generator=g)) for i in range(K)]
        x = [Piece("text", torch.tensor([18 + n % 6, 5 + K])), Piece("image", torch.randn(1, 6, generator=g))]
        data.append(Example(x, steps, Piece("text", torch.tensor([5 + (3 * n + K) % 19]))))
    return data


def test_unildr_trains_and_generates_on_janus_tiny():
    torch.manual_seed(0)
    model = UniLaDiR(config())
    assert isinstance(model.backbone, JanusBackbone)
    data = chain_data()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(25):
        terms = model.loss(data)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        losses.append(terms.total.item())
    assert all(math.isfinite(v) for v in losses)
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5, losses
    model.eval()
    gen = model.generate(data, generator=torch.Generator().manual_seed(0))      # <bot> stopping
    assert len(gen.answers) == len(data)
    for b, z in enumerate(gen.latents):
        assert z.shape == (int(gen.n_blocks[b]), 4, 16) and int(gen.n_blocks[b]) <= 4
        assert gen.stop_probs[b].shape == (int(gen.n_blocks[b]) + 1,)
    kw = dict(force_blocks=[1, 2, 0, 1, 3, 2], method="midpoint")
    a = model.generate(data, generator=torch.Generator().manual_seed(2), **kw)
    b = model.generate(data, generator=torch.Generator().manual_seed(2), use_cache=False, **kw)
    assert a.n_blocks.tolist() == kw["force_blocks"]
    for za, zb in zip(a.latents, b.latents, strict=True):
        torch.testing.assert_close(za, zb, rtol=0, atol=1e-5)
    assert [x.tolist() for x in a.answers] == [x.tolist() for x in b.answers]


def test_unildr_action_output_with_mot_on_janus_tiny():
    torch.manual_seed(0)
    model = UniLaDiR(config(output="action", mot=True, action_horizon=3, feature_dims={"image": 6}))
    assert model.backbone.n_experts == 2
    g = torch.Generator().manual_seed(0)
    data = [Example([Piece("text", torch.tensor([5, 6])), Piece("image", torch.randn(2, 6, generator=g))],
                    [Step("image", torch.randn(2, 6, generator=g)) for _ in range(K)],
                    Piece("action", torch.randn(3, 7, generator=g))) for K in (0, 1, 2)]
    terms = model.loss(data)
    terms.total.backward()
    w = model.backbone.action_layers[0].self_attn.q_proj.weight
    assert w.grad is not None and float(w.grad.abs().sum()) > 0                  # the action expert learns
    model.eval()
    kw = dict(force_blocks=[1, 0, 2])
    a = model.generate(data, generator=torch.Generator().manual_seed(4), **kw)
    b = model.generate(data, generator=torch.Generator().manual_seed(4), use_cache=False, **kw)
    assert a.actions.shape == (3, 3, 7) and torch.isfinite(a.actions).all()
    torch.testing.assert_close(a.actions, b.actions, rtol=0, atol=1e-5)


def test_a_local_checkpoint_loads_from_safetensors_only(tmp_path):
    from transformers import JanusForConditionalGeneration

    from unildr_lab.backbones.janus import load_janus

    torch.manual_seed(0)
    src = JanusForConditionalGeneration._from_config(tiny_janus_config(32, 1, 4, 64, 64))
    src.save_pretrained(tmp_path / "st", safe_serialization=True)
    got = load_janus(tmp_path / "st", dtype=torch.float32)
    name = "model.language_model.layers.0.self_attn.q_proj.weight"
    assert torch.equal(got.state_dict()[name], src.state_dict()[name])
    (tmp_path / "bin").mkdir()                                          # a pickled pytorch_model.bin only
    (tmp_path / "bin" / "config.json").write_text((tmp_path / "st" / "config.json").read_text())
    torch.save(src.state_dict(), tmp_path / "bin" / "pytorch_model.bin")
    with pytest.raises(BackboneError, match="could not load Janus weights"):
        load_janus(tmp_path / "bin")


def test_kit_words_start_from_janus_rows():
    from unildr_lab.backbones.janus_text import identity_token_ids, init_text_from_janus, tokenizer_token_ids
    from unildr_lab.vocab import Vocab
    vocab = Vocab(["red", "blue", "at"])
    torch.manual_seed(0)
    model = UniLaDiR(config(vocab_size=len(vocab)))
    E, W = model.backbone.embed_tokens.weight, model.backbone.lm_head.weight
    before = model.embed.features.token.weight.detach().clone()
    ids = identity_token_ids(vocab, model.backbone.vocab_size)
    assert init_text_from_janus(model, vocab, ids) == 3
    red = vocab.stoi["red"]
    torch.testing.assert_close(model.embed.features.token.weight[red], E[red])
    torch.testing.assert_close(model.heads.lm.weight[red], W[red])
    torch.testing.assert_close(model.embed.features.token.weight[:5], before[:5])   # specials kept
    # a tokenizer that splits words into two tokens: the rows are the means
    fake = {" red": [5, 7], " blue": [3], " at": [6, 2]}
    ids = tokenizer_token_ids(vocab, fake.__getitem__, model.backbone.vocab_size)
    init_text_from_janus(model, vocab, ids)
    torch.testing.assert_close(model.embed.features.token.weight[red], E[[5, 7]].mean(0))
    torch.testing.assert_close(model.heads.lm.weight[red], W[[5, 7]].mean(0))
    with pytest.raises(BackboneError, match="outside the model's vocabulary"):
        tokenizer_token_ids(vocab, lambda text: [10_000], model.backbone.vocab_size)
    with pytest.raises(BackboneError, match="no token for the word"):
        tokenizer_token_ids(vocab, lambda text: [], model.backbone.vocab_size)
    with pytest.raises(BackboneError, match="raise its vocab_size"):
        identity_token_ids(Vocab([f"w{i}" for i in range(100)]), model.backbone.vocab_size)


def test_runs_train_on_janus_tiny_starts_the_words_from_janus(tmp_path):
    from unildr_lab import runs
    model = runs.train("pointer-chase", "unildr", seed=0, out=None, steps=1, backbone="janus-tiny",
                       progress=False, batch_size=2, lr=0.0,
                       model_overrides=dict(hidden_size=32, num_layers=1, num_heads=4))
    E = model.backbone.embed_tokens.weight
    word = 7                                      # a task word (ids 0-4 are the specials)
    torch.testing.assert_close(model.embed.features.token.weight[word], E[word])


def test_pointer_chase_images_go_through_the_siglip_tower_on_janus(tmp_path):
    import numpy as np

    from unildr_lab import runs
    from unildr_lab.backbones.janus_images import SiglipImageEncoder
    from unildr_lab.tasks import get_task
    from unildr_lab.tasks.pointer_chase import render
    task = get_task("pointer-chase")
    model = runs.train("pointer-chase", "unildr", seed=0, out=tmp_path / "run", steps=2,
                       backbone="janus-tiny", progress=False, batch_size=2, task=task,
                       model_overrides=dict(hidden_size=32, num_layers=1, num_heads=4))
    assert isinstance(task.encoder, SiglipImageEncoder)
    assert task.feature_dims == {"image": 32} and model.cfg.feature_dims["image"] == 32
    ex = task.sample(1, seed=0)[0]
    grid = render(task.cfg, ex.meta["puzzle"])
    with torch.no_grad():
        direct = model.backbone.image_features(task.encoder.preprocess(grid))[0].float()
    torch.testing.assert_close(ex.inputs[0].data, direct)                   # x: SigLIP tokens (N, D)
    assert ex.inputs[0].data.shape == (4, 32)
    image_steps = [s for s in ex.steps if s.modality == "image"]
    assert all(s.features.shape == (1, 32) for s in image_steps)            # steps: one pooled token
    loaded, task2, _ = runs.load_run(tmp_path / "run")
    assert isinstance(task2.encoder, SiglipImageEncoder)
    torch.testing.assert_close(task2.sample(1, seed=0)[0].inputs[0].data, ex.inputs[0].data)
    with pytest.raises(ValueError, match="uint8"):
        task.encoder(grid.astype(np.float32))


def test_runs_train_from_a_local_janus_folder_with_its_tokenizer(tmp_path):
    """The real-weights path end to end, offline: a saved tiny Janus plus a word-level tokenizer
    and an image processor in the same folder; the kit's words take the rows of their tokenizer
    ids, the images go through the folder's processor and SigLIP tower."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import JanusForConditionalGeneration, JanusImageProcessorPil, PreTrainedTokenizerFast

    from unildr_lab import runs
    from unildr_lab.backbones.janus_images import SiglipImageEncoder
    from unildr_lab.tasks import get_task

    task = get_task("pointer-chase")
    words = [w for w in task.vocab.itos if not w.startswith("<")]
    vocab = {"<unk>": 0, **{w: 3 + i for i, w in enumerate(reversed(words))}}   # not the kit's ids
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    folder = tmp_path / "janus"
    torch.manual_seed(0)
    jcfg = tiny_janus_config(32, num_layers=1, num_heads=4, max_positions=256, vocab_size=64)
    JanusForConditionalGeneration._from_config(jcfg, attn_implementation="sdpa").save_pretrained(folder)
    PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>").save_pretrained(folder)
    processor = JanusImageProcessorPil(size={"height": 16, "width": 16}, image_mean=[0.25] * 3,
                                       image_std=[0.5] * 3)              # not the defaults
    processor.save_pretrained(folder)
    model = runs.train("pointer-chase", "unildr", seed=0, out=tmp_path / "run", steps=1, backbone="janus",
                       janus_path=str(folder), progress=False, batch_size=2, lr=0.0, task=task,
                       model_overrides=dict(max_positions=256))
    red = task.vocab.stoi["red"]
    torch.testing.assert_close(model.embed.features.token.weight[red],
                               model.backbone.embed_tokens.weight[vocab["red"]].float())
    assert isinstance(task.encoder, SiglipImageEncoder)
    assert tuple(task.encoder.processor.background_color) == (63, 63, 63)    # the folder's processor
    _, task2, _ = runs.load_run(tmp_path / "run")                        # read again from janus_path
    assert tuple(task2.encoder.processor.background_color) == (63, 63, 63)
    bare = JanusForConditionalGeneration._from_config(jcfg, attn_implementation="sdpa")
    bare.save_pretrained(tmp_path / "bare")
    processor.save_pretrained(tmp_path / "bare")                          # no tokenizer only
    with pytest.raises(BackboneError, match="no usable tokenizer"):
        runs.train("pointer-chase", "unildr", seed=0, out=None, steps=1, backbone="janus",
                   janus_path=str(tmp_path / "bare"), progress=False, batch_size=2,
                   model_overrides=dict(max_positions=256))
