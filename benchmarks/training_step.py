"""The packed training step against a loop of one forward pass per stream.

The three packed passes: docs/design.md#the-three-packed-passes-and-their-masks.

    python benchmarks/training_step.py [--blocks 2 4 8] [--batch 16] [--reps 5]

One step = ``loss.backward()`` of the joint loss. *Packed* is :meth:`UniLaDiR.loss` (three
passes: latent encoding, continuation, diffusion); *loop* is
:func:`unildr_lab.reference.reference_loss`, which gives the same loss terms from one pass
per teacher step, per target stream, for the output and per noisy block, each over its own
unpacked sequence (batched across the examples of the batch, so only the packing of streams
differs). Matmul FLOPs of a step are counted with ``torch.utils.flop_counter``; the FLOP ratio
shows how much of the time ratio is extra work and how much per-pass overhead.

The model is the pointer-chase preset (hidden 128, 4 layers) with random weights; an example
is ``x`` = 20 image patches + 4 question tokens (24 tokens), K teacher steps alternating
text (3 tokens) and image (9 patches), and a one-token answer. The same measurement is part
of ``benchmarks/run.py``.
"""

from __future__ import annotations

import argparse

import torch
from flops import count_flops
from timing import loglog_slope, median_seconds, paired_medians, single_thread

from unildr_lab import UniLaDiR, UniLaDiRConfig
from unildr_lab.chain import Example, Piece, Step
from unildr_lab.reference import reference_loss


def make_model(seed: int = 0, max_blocks: int = 16) -> UniLaDiR:
    """The pointer-chase-sized model with random weights (speed does not depend on them)."""
    torch.manual_seed(seed)
    cfg = UniLaDiRConfig(vocab_size=64, feature_dims={"image": 48}, hidden_size=128, num_layers=4,
                         num_heads=4, d_latent=32, max_blocks=max_blocks, max_target_tokens=32)
    return UniLaDiR(cfg)


def chain_batch(batch: int, K: int, x_len: int = 24, seed: int = 0) -> list[Example]:
    """``batch`` examples of K steps: x = (x_len - 4) image patches + 4 tokens; steps alternate
    text (3 tokens) and image (9 patches); y = one answer token."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(batch):
        steps = [Step("text", torch.randint(5, 64, (3,), generator=g)) if i % 2 == 0
                 else Step("image", torch.randn(9, 48, generator=g)) for i in range(K)]
        x = [Piece("image", torch.randn(x_len - 4, 48, generator=g)),
             Piece("text", torch.randint(5, 64, (4,), generator=g))]
        out.append(Example(x, steps, Piece("text", torch.randint(5, 64, (1,), generator=g))))
    return out


def packed_loss(model, examples):
    return model.loss(examples)


def training_step(model: UniLaDiR, examples: list[Example], loss_fn=packed_loss) -> None:
    """Forward and backward of the joint loss (the optimiser update is the same for both)."""
    model.zero_grad(set_to_none=True)
    loss_fn(model, examples).total.backward()


def step_flops(model: UniLaDiR, examples: list[Example], loss_fn=packed_loss) -> int:
    """Matmul FLOPs (linear layers and attention, forward + backward) of one training step."""
    return count_flops(lambda: training_step(model, examples, loss_fn))


def packed_vs_loop(blocks=(2, 4, 8), batch: int = 16, reps: int = 5, x_len: int = 24) -> list[dict]:
    """Median seconds of a packed step and of the loop step, and their ratio, for each K."""
    model = make_model()
    rows = []
    for K in blocks:
        exs = chain_batch(batch, K, x_len)
        t = paired_medians({"packed": lambda e=exs: training_step(model, e),
                            "loop": lambda e=exs: training_step(model, e, reference_loss)}, reps)
        packed, loop = t["packed"], t["loop"]
        fp, fl = step_flops(model, exs), step_flops(model, exs, reference_loss)
        rows.append({"K": K, "batch": batch, "x_len": x_len, "packed_s": packed, "loop_s": loop,
                     "speedup": loop / packed, "packed_gflop": fp / 1e9, "loop_gflop": fl / 1e9,
                     "flop_ratio": fl / fp})
    return rows


def scaling(blocks=(2, 4, 8, 16), x_lens=(24, 48, 96, 192), batch: int = 16, reps: int = 5,
            K_for_length: int = 4, x_len_for_blocks: int = 24) -> dict:
    """Packed-step time as K doubles (x_len fixed) and as the input length doubles (K fixed),
    with the growth exponent ``d log(time) / d log(size)`` of each series."""
    model = make_model(max_blocks=max(*blocks, K_for_length))

    def step_time(K: int, x_len: int) -> float:
        exs = chain_batch(batch, K, x_len)
        return median_seconds(lambda: training_step(model, exs), reps)

    by_k = [step_time(K, x_len_for_blocks) for K in blocks]
    by_x = [step_time(K_for_length, n) for n in x_lens]
    return {"batch": batch,
            "blocks": {"K": list(blocks), "x_len": x_len_for_blocks, "seconds": by_k,
                       "exponent": loglog_slope(list(blocks), by_k)},
            "input_length": {"x_len": list(x_lens), "K": K_for_length, "seconds": by_x,
                             "exponent": loglog_slope(list(x_lens), by_x)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    single_thread()
    print(f"{'K':>3} {'packed s':>9} {'loop s':>8} {'speed-up':>9} {'FLOP ratio':>11}")
    for r in packed_vs_loop(args.blocks, args.batch, args.reps):
        print(f"{r['K']:>3} {r['packed_s']:>9.4f} {r['loop_s']:>8.4f} {r['speedup']:>8.2f}x "
              f"{r['flop_ratio']:>10.2f}x")


if __name__ == "__main__":
    main()
