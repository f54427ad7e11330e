"""Data-parallel training for the kit's :class:`~unildr_lab.train.Trainer` (``docs/design.md#commands``).

    torchrun --standalone --nproc_per_node 2 -m unildr_lab.distributed \
        --task pointer-chase --variant unildr --steps 800 --out runs/dp2
    python -m unildr_lab.distributed ...           # the same script, one process (the default)

Every process builds the same model; ``batch_fn(step)`` returns the *global* batch and rank r
keeps examples ``r::world_size`` (:func:`shard`); the loss runs through
``DistributedDataParallel`` (gloo on CPU), which averages the gradients over the processes
during ``backward``; only rank 0 writes checkpoints, every rank reads them on ``--resume``.
``accelerate launch`` sets the same environment (RANK, WORLD_SIZE, MASTER_ADDR/PORT) as
``torchrun``, so it runs this script too.

**What equals what.** The kit's losses are token means. The mean of the shard losses equals the
global loss when every shard holds the same number of examples *and tokens* (e.g. examples
of one shape); otherwise data parallelism weighs shards equally, as usual. The noise of the
flow objective (``eps_i``, ``t_i`` of each block, paper Eq. 4) is drawn by the model from
torch's global RNG, so it would depend on how the batch is split: around each loss the trainer
passes the model a noise source instead, one seed per block of ``(seed, step, global example
index, block)`` (:func:`block_seeds`, ``UniLaDiR.noise_seeds``, drawn by
:func:`unildr_lab.generators.seeded_noise`), the same whatever the split and on resume. With it,
N processes give the parameters of one process on the same global batch up to float summation
order (tests/test_distributed.py). Not covered: the noise of the flow-matching *action* head
(:mod:`unildr_lab.action_head`), still global-RNG.

This module is the library part; :func:`unildr_lab.runs.train` uses it (one rank of a launch
when ``WORLD_SIZE`` is set), and it never imports :mod:`unildr_lab.runs` itself: the command
below gets ``runs.train`` passed in.

**DeepSpeed ZeRO-1 (GPU, Janus size) through accelerate.** ZeRO-1 shards the AdamW moments
over the GPUs (the 1.5 B model's fp32 moments alone are 12 GB). DeepSpeed owns backward and
the optimizer step, so it needs the loop below instead of ``Trainer.fit`` (the Trainer would
need a ``backward``/``step`` hook to host it); config: ``benchmarks/accelerate_zero1.yaml``::

    accelerate launch --config_file benchmarks/accelerate_zero1.yaml train_janus.py

    accelerator = Accelerator()                          # reads the DeepSpeed section
    step_module, opt = accelerator.prepare(LossModule(model), torch.optim.AdamW(params, lr))
    for step in range(steps):
        examples = shard(batch_fn(step), accelerator.process_index, accelerator.num_processes)
        terms = step_module(loss_fn, examples, step)
        accelerator.backward(terms.total)                # ZeRO-1: reduce-scatter of gradients
        accelerator.clip_grad_norm_(step_module.parameters(), 1.0)
        opt.step(); opt.zero_grad()
        if accelerator.is_main_process and step % ckpt_every == 0:
            save_model(out, accelerator.unwrap_model(step_module).model, config)
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, replace

import torch
import torch.distributed as dist
from torch import nn

from .model import LossTerms, UniLaDiR
from .numerics import at_least_f32
from .tasks import TOYS
from .train import Trainer


@dataclass(frozen=True)
class DistEnv:
    """Where this process sits: rank in [0, world_size); world_size 1 = single process."""

    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(backend: str = "gloo") -> DistEnv:
    """Join the process group ``torchrun``/``accelerate launch`` describe in the environment
    (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT); without them, a single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return DistEnv()
    rank = int(os.environ["RANK"])
    if not dist.is_initialized():
        dist.init_process_group(backend, rank=rank, world_size=world)
    return DistEnv(rank, world)


def shard(batch: list, rank: int, world_size: int) -> list:
    """Rank r's part of a global batch: examples ``r::world_size`` (equal sizes required, so
    that the shard losses average to the global loss)."""
    if len(batch) % world_size:
        raise ValueError(f"a global batch of {len(batch)} examples does not split evenly over "
                         f"{world_size} processes; use a batch size divisible by {world_size}")
    return batch[rank::world_size]


def block_seeds(seed: int, step: int, indices: list[int], examples: list) -> list[int]:
    """One seed per thought block of ``examples`` (global batch positions ``indices``), in the
    order the model concatenates the blocks (examples in order, blocks 1..K_b)."""
    return [((seed * 1_000_003 + step) * 100_003 + i) * 1_009 + k
            for i, ex in zip(indices, examples, strict=True) for k in range(ex.n_steps)]


class LossModule(nn.Module):
    """``forward(loss_fn, examples, step) = loss_fn(model, examples, step)``: the loss as a module
    call, so DDP (or an accelerate/DeepSpeed engine) sees the forward it must synchronise."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, loss_fn, examples, step):
        return loss_fn(self.model, examples, step)


@dataclass
class _AllReducedTerms(LossTerms):
    """Shard loss terms whose logged floats are the means over all processes."""

    def floats(self) -> dict[str, float]:
        keys = ("cont", "out", "stop", "diff", "total")
        vals = torch.stack([at_least_f32(getattr(self, k).detach()) for k in keys])
        dist.all_reduce(vals)
        return dict(zip(keys, (vals / dist.get_world_size()).tolist(), strict=True))


class DistributedTrainer(Trainer):
    """:class:`Trainer` over ``env.world_size`` processes (one process: a plain Trainer, plus
    per-example noise if ``example_noise``). ``batch_fn(step)`` returns the global batch."""

    def __init__(self, model: nn.Module, cfg, batch_fn, loss_fn, out=None, eval_fn=None,
                 extra_config=None, on_step=None, env: DistEnv | None = None,
                 example_noise: bool = True, on_eval=None):
        self.env = env or init_distributed()
        self._global_batch, self._loss_fn = batch_fn, loss_fn
        cfg = replace(cfg, progress=cfg.progress and self.env.is_main)
        super().__init__(model, cfg, self._shard, self._sharded_loss, out, eval_fn,
                         extra_config, on_step, on_eval)
        self.example_noise = example_noise and isinstance(model, UniLaDiR)
        self.ddp = None
        if self.env.world_size > 1:
            # find_unused_parameters: which heads and placeholders a batch uses depends on its
            # chains; parameters unused on every rank keep grad None, as in one process
            self.ddp = nn.parallel.DistributedDataParallel(LossModule(model),
                                                           find_unused_parameters=True)

    def _shard(self, step: int):
        batch = self._global_batch(step)
        idx = list(range(len(batch)))
        return shard(idx, self.env.rank, self.env.world_size), shard(batch, self.env.rank,
                                                                     self.env.world_size)

    def _sharded_loss(self, model, batch, step):
        idx, examples = batch
        if self.example_noise:
            self.model.noise_seeds = block_seeds(self.cfg.seed, step, idx, examples)
        try:
            if self.ddp is None:
                return self._loss_fn(model, examples, step)
            t = self.ddp(self._loss_fn, examples, step)
            return _AllReducedTerms(t.cont, t.out, t.stop, t.diff, t.total)
        finally:
            if self.example_noise:
                self.model.noise_seeds = None   # a loss outside the trainer draws as usual

    def save(self) -> None:
        if self.env.is_main:
            super().save()
        if self.env.world_size > 1:
            dist.barrier()                   # the checkpoint is complete before anyone reads it

    def _evaluate(self) -> None:
        if self.env.is_main:
            super()._evaluate()


# --- the command ---------------------------------------------------------------------------------

def main(argv: list[str] | None = None, train=None) -> int:
    """The command: :func:`unildr_lab.runs.train` as one rank of this launch (it reads the launch
    from the environment: a :class:`DistributedTrainer` when ``WORLD_SIZE > 1``). ``train`` is
    ``runs.train``, passed in (see the module doc)."""
    p = argparse.ArgumentParser(prog="python -m unildr_lab.distributed",
                                description="data-parallel training (run under torchrun)")
    p.add_argument("--task", default="pointer-chase", choices=TOYS)
    p.add_argument("--variant", default="unildr")
    p.add_argument("--backbone", default="tiny", choices=("tiny", "janus-tiny"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="global batch (default: the preset)")
    p.add_argument("--out", required=True)
    p.add_argument("--resume", action="store_true")
    args = p.parse_args(argv)
    if train is None:
        raise ValueError("distributed.main needs train=unildr_lab.runs.train")
    torch.set_num_threads(max(1, torch.get_num_threads() // int(os.environ.get("WORLD_SIZE", "1"))))
    extra = {"batch_size": args.batch_size} if args.batch_size else {}
    train(args.task, args.variant, args.seed, args.out, args.steps, args.backbone, args.resume, **extra)
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    # the command only: run as a script this module is `__main__`, and unildr_lab.runs imports
    # the library module unildr_lab.distributed, never this one
    from unildr_lab.runs import train as _train
    raise SystemExit(main(train=_train))
