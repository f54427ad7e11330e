"""Uni-LaDiR on the full-size Janus-Pro-1.5B architecture, on CPU (docs/design.md#backbones).

    OMP_NUM_THREADS=2 python benchmarks/janus_scale.py [--steps 3] [--batch 2] [--lora-rank 8]

Builds the Janus-Pro-1B/1.5B language model from its published configuration (below; random
weights, nothing downloaded; a tiny vision tower, which the kit's toy does not use) in bf16,
adds LoRA adapters (``peft``) on q/k/v/o of every decoder layer and freezes everything else
of the backbone, then runs a few Uni-LaDiR training steps (the kit's Trainer, bf16 autocast)
on pointer-chase examples and a few generation calls. Prints parameters, trainable
parameters, peak memory (RSS), seconds per training step and per generated thought block.
"""

from __future__ import annotations

import argparse
import gc
import resource
import time

import torch

from unildr_lab import UniLaDiR
from unildr_lab.backbones.janus import JanusBackbone
from unildr_lab.runs import model_config
from unildr_lab.sampler import generate_chain
from unildr_lab.tasks import get_task
from unildr_lab.train import TrainConfig, Trainer

# deepseek-community/Janus-Pro-1B config.json, text_config (a LLaMA decoder)
JANUS_PRO_TEXT = dict(model_type="llama", hidden_size=2048, num_hidden_layers=24,
                      num_attention_heads=16, num_key_value_heads=16, intermediate_size=5632,
                      vocab_size=102400, max_position_embeddings=16384, rms_norm_eps=1e-6,
                      hidden_act="silu", rope_parameters={"rope_type": "default", "rope_theta": 10000.0})
TINY_VISION = dict(hidden_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32,
                   patch_size=16, num_image_tokens=4, projection_dim=2048)
TINY_VQ = dict(embed_dim=8, num_embeddings=16, latent_channels=32, base_channels=32,
               channel_multiplier=[1, 1], num_res_blocks=1, projection_dim=2048,
               image_token_embed_dim=2048)
LORA_TARGETS = r"^(language_model\.layers|action_layers)\.\d+\.self_attn\.(q|k|v|o)_proj$"


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20     # Linux: KiB


def build_backbone(num_layers: int, mot: bool, lora_rank: int) -> JanusBackbone:
    from peft import LoraConfig, inject_adapter_in_model
    from transformers import JanusConfig, JanusForConditionalGeneration

    text = {**JANUS_PRO_TEXT, "num_hidden_layers": num_layers}
    cfg = JanusConfig(text_config=text, vision_config=TINY_VISION, vq_config=TINY_VQ,
                      tie_word_embeddings=False)
    janus = JanusForConditionalGeneration._from_config(cfg, attn_implementation="sdpa",
                                                       dtype=torch.bfloat16)
    backbone = JanusBackbone(janus, n_experts=2 if mot else 1, max_positions=2048)
    del janus
    gc.collect()
    if lora_rank:       # marks only the adapters trainable, inside the backbone
        inject_adapter_in_model(LoraConfig(r=lora_rank, lora_alpha=2 * lora_rank, lora_dropout=0.0,
                                           target_modules=LORA_TARGETS), backbone)
    else:               # frozen layers: only the last decoder layer and the final norm train
        backbone.requires_grad_(False)
        backbone.language_model.layers[-1].requires_grad_(True)
        backbone.language_model.norm.requires_grad_(True)
    return backbone


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=3, help="training steps")
    p.add_argument("--batch", type=int, default=2, help="examples per step")
    p.add_argument("--blocks", type=int, default=2, help="thought blocks per generation call")
    p.add_argument("--lora-rank", type=int, default=8, help="0: frozen layers instead of LoRA")
    p.add_argument("--num-layers", type=int, default=24, help="fewer for a quick smoke run")
    p.add_argument("--mot", action="store_true", help="mixture of transformers (2 experts)")
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    torch.manual_seed(0)
    backbone = build_backbone(args.num_layers, args.mot, args.lora_rank)
    task = get_task("pointer-chase")
    text = JANUS_PRO_TEXT
    cfg = model_config(task, "unildr", backbone="janus", hidden_size=text["hidden_size"],
                       num_layers=args.num_layers, num_heads=text["num_attention_heads"],
                       max_positions=2048, mot=args.mot)
    model = UniLaDiR(cfg, backbone=backbone)
    build_s = time.perf_counter() - t0
    n_all = sum(p.numel() for p in model.parameters())
    n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    n_lm = sum(p.numel() for p in backbone.language_model.parameters())
    print(f"torch threads {torch.get_num_threads()}; built in {build_s:.1f} s; "
          f"peak RSS {peak_rss_gib():.2f} GiB")
    print(f"parameters: {n_all / 1e9:.3f} B total (language model {n_lm / 1e9:.3f} B incl. LoRA, "
          f"LM head {backbone.lm_head.weight.numel() / 1e6:.0f} M), "
          f"trainable {n_train / 1e6:.2f} M ({100 * n_train / n_all:.2f} %)")

    # --- training: the kit's Trainer, bf16 autocast, pointer-chase batches --------------------------
    tcfg = TrainConfig(steps=args.steps, batch_size=args.batch, lr=1e-4, warmup_frac=0.0,
                       bf16=True, ckpt_every=0, log_every=1, progress=False)
    marks = []
    trainer = Trainer(model, tcfg, batch_fn=lambda step: task.batch(step, args.batch, 0),
                      loss_fn=lambda m, b, step: m.loss(b),
                      on_step=lambda m, step: marks.append(time.perf_counter()))
    res = trainer.fit()
    marks.append(time.perf_counter())
    step_s = [b - a for a, b in zip(marks, marks[1:], strict=False)]
    for row, s in zip(res.history, step_s, strict=True):
        print(f"  step {row['step']}: loss {row['total']:.3f}  {s:.1f} s")
    later = step_s[1:] or step_s
    print(f"training: {sum(later) / len(later):.1f} s/step (after the first, {step_s[0]:.1f} s); "
          f"batch {args.batch}; peak RSS {peak_rss_gib():.2f} GiB")

    # --- generation: fixed-length chains (per-block time) and one free-stopping call -------------
    model.eval()
    exs = task.sample(args.batch, seed=0)
    times = {}
    with torch.no_grad():
        for K in (0, args.blocks):
            g = torch.Generator().manual_seed(1)
            t = time.perf_counter()
            generate_chain(model, exs, force_blocks=[K] * len(exs), generator=g)
            times[K] = time.perf_counter() - t
        t = time.perf_counter()
        gen = model.generate(exs, max_blocks=args.blocks, generator=torch.Generator().manual_seed(2))
        free_s = time.perf_counter() - t
    per_block = (times[args.blocks] - times[0]) / args.blocks
    print(f"generation: prefix {times[0]:.2f} s, {args.blocks} blocks {times[args.blocks]:.2f} s -> "
          f"{per_block:.2f} s per block ({cfg.ode_steps} Euler steps, batch {len(exs)}); "
          f"<bot>-stopping call {free_s:.2f} s, blocks {gen.n_blocks.tolist()}, "
          f"answers {[task.vocab.decode(a) for a in gen.answers]}")
    print(f"peak RSS {peak_rss_gib():.2f} GiB")


if __name__ == "__main__":
    main()
