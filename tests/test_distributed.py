"""Data-parallel training (unildr_lab.distributed): 2 CPU processes (gloo, 127.0.0.1) on a global
batch give the loss and parameters of 1 process on the same batch; only rank 0 writes."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from unildr_lab import UniLaDiR, UniLaDiRConfig
from unildr_lab.chain import Example, Piece, Step
from unildr_lab.distributed import DistEnv, DistributedTrainer, init_distributed, shard
from unildr_lab.train import TrainConfig, Trainer

CFG = dict(hidden_size=32, num_layers=2, num_heads=4, d_latent=16, vocab_size=24,
           feature_dims={"image": 6}, max_positions=64, max_blocks=4, max_answer_tokens=2)
TRAIN = dict(steps=4, lr=1e-2, warmup_frac=0.0, ckpt_every=2, log_every=1, progress=False, seed=3)
GLOBAL_BATCH = 4


def global_batch(step: int) -> list[Example]:
    """Examples of one shape (so every shard holds the same number of tokens), new content
    every step: x = 2 tokens + 1 image patch; s_1 text, s_2 image; y = 1 token."""
    g = torch.Generator().manual_seed(100 + step)
    out = []
    for _ in range(GLOBAL_BATCH):
        tokens = lambda n: torch.randint(5, 24, (n,), generator=g)       # noqa: E731
        x = [Piece("text", tokens(2)), Piece("image", torch.randn(1, 6, generator=g))]
        steps = [Step("text", tokens(2)), Step("image", torch.randn(2, 6, generator=g))]
        out.append(Example(x, steps, Piece("text", tokens(1))))
    return out


def loss_fn(model, batch, step):
    return model.loss(batch)


def make_trainer(env: DistEnv, out: Path | None, example_noise: bool = True, cls=DistributedTrainer):
    torch.manual_seed(0)
    model = UniLaDiR(UniLaDiRConfig(**CFG))
    kw = dict(env=env, example_noise=example_noise) if cls is DistributedTrainer else {}
    return cls(model, TrainConfig(**TRAIN), global_batch, loss_fn, out=out, **kw), model


def _no_save(*args, **kwargs):
    raise AssertionError("a rank other than 0 wrote a checkpoint")


def _worker(rank: int, world: int, port: int, out: str, results: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)          # see test_two_processes_equal_one
    import unildr_lab.train as train_module
    if rank:
        train_module.save_model = _no_save
    env = init_distributed()
    assert (env.rank, env.world_size) == (rank, world)
    trainer, model = make_trainer(env, Path(out) / "full")
    res = trainer.fit()
    save_file({n: p.detach().contiguous() for n, p in model.named_parameters()},
              str(Path(results) / f"rank{rank}.safetensors"))
    (Path(results) / f"rank{rank}.json").write_text(json.dumps(res.history))
    make_trainer(env, Path(out) / "resumed")[0].fit(stop_at=2)     # interrupted after 2 steps ...
    trainer, model = make_trainer(env, Path(out) / "resumed")
    trainer.fit(resume=True)                                        # ... every rank reads it back
    save_file({n: p.detach().contiguous() for n, p in model.named_parameters()},
              str(Path(results) / f"resumed{rank}.safetensors"))
    torch.distributed.destroy_process_group()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_shard():
    assert shard(list(range(6)), 1, 3) == [1, 4]
    assert sum((shard(list(range(6)), r, 2) for r in range(2)), []) == [0, 2, 4, 1, 3, 5]
    with pytest.raises(ValueError, match="does not split evenly over 4"):
        shard(list(range(6)), 0, 4)


def test_single_process_by_default(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert init_distributed() == DistEnv(0, 1)


def test_one_process_without_example_noise_is_the_plain_trainer():
    a, ma = make_trainer(DistEnv(), None, example_noise=False)
    b, mb = make_trainer(DistEnv(), None, cls=Trainer)
    ha, hb = a.fit().history, b.fit().history
    assert [r["total"] for r in ha] == [r["total"] for r in hb]
    for (n, p), (_, q) in zip(ma.named_parameters(), mb.named_parameters(), strict=True):
        assert torch.equal(p, q), n


def test_example_noise_does_not_depend_on_the_split():
    torch.manual_seed(0)
    gen = UniLaDiR(UniLaDiRConfig(**CFG)).generator
    z = torch.randn(4, 4, 16)
    whole = gen.training_inputs(z, seeds=[11, 12, 13, 14])
    part = gen.training_inputs(z[[1, 3]], seeds=[12, 14])
    assert torch.equal(part.z_in, whole.z_in[[1, 3]]) and torch.equal(part.t, whole.t[[1, 3]])
    with pytest.raises(ValueError, match="1 noise seeds for 4 thought blocks"):
        gen.training_inputs(z, seeds=[1])


def test_the_trainer_passes_the_model_per_block_seeds_only_around_its_losses():
    from unildr_lab.distributed import block_seeds
    torch.manual_seed(0)
    model = UniLaDiR(UniLaDiRConfig(**CFG))
    seen = []

    def recording(m, batch, step):
        seen.append(m.noise_seeds)
        return m.loss(batch)

    DistributedTrainer(model, TrainConfig(**{**TRAIN, "steps": 2}), global_batch, recording,
                       env=DistEnv()).fit()
    assert seen == [block_seeds(TRAIN["seed"], s, list(range(GLOBAL_BATCH)), global_batch(s)) for s in (0, 1)]
    assert model.noise_seeds is None                                 # a later loss draws as usual
    l2 = UniLaDiR(UniLaDiRConfig(**{**CFG, "generator": "l2"})).generator
    z = torch.randn(2, 4, 16)                                        # l2 draws nothing: seeds unused
    assert torch.equal(l2.training_inputs(z, seeds=[1, 2]).target, l2.training_inputs(z).target)


def test_example_noise_with_diffusion_samples_keeps_the_first_draw_and_the_split():
    """M draws per block, copy-major: draw 0 is the single-sample draw, and a shard gets the
    same draws of its blocks as the whole batch."""
    torch.manual_seed(0)
    gen = UniLaDiR(UniLaDiRConfig(**CFG)).generator
    z = torch.randn(4, 4, 16)
    seeds = [11, 12, 13, 14]
    one, three = gen.training_inputs(z, seeds=seeds), gen.training_inputs(z, 3, seeds)
    assert three.z_in.shape == (12, 4, 16) and three.t.shape == (12,)
    assert torch.equal(three.z_in[:4], one.z_in) and torch.equal(three.t[:4], one.t)
    assert not torch.equal(three.t[4:8], one.t)                      # later draws are new ones
    part = gen.training_inputs(z[[1, 3]], 3, [12, 14])
    rows = [1, 3, 5, 7, 9, 11]
    assert torch.equal(part.z_in, three.z_in[rows]) and torch.equal(part.t, three.t[rows])
    torch.testing.assert_close(part.target, three.target[rows])


# Why float64, and where the tolerances come from. One process and two processes compute the
# same gradient with the batch sums in another order (two half-batch sums, then the all-reduce
# mean). That changes each gradient element by a few units of roundoff of the sum:
# |dg| <= n * u * sum|terms|, with u the unit roundoff and n the reduction length. AdamW then
# divides by sqrt(v) + eps: an element whose gradient is near zero turns a roundoff-sized dg
# into an update difference of up to dg / eps (eps = 1e-8), times lr per step. In float32
# (u = 6e-8) that worst case is above 1e-5 after a few steps, and which element gets there
# depends on the processor's kernels: a fixed float32 tolerance is a guess about one machine.
# In float64 (u = 1.1e-16) the same worst case, n * sum|terms| <= 1e3 for this model, is
# 4 steps * lr 1e-2 * 1e3 * 1.1e-16 / 1e-8 = 4.4e-10 per parameter; ATOL_F64 is that bound,
# rounded up. A real error of data parallelism (a wrong average, a missed shard, unsynchronised
# noise) moves parameters by O(lr) = 1e-2, eight orders of magnitude above it. The losses and
# gradient norms are sums without the 1/eps amplification: relative 1e3 * u = 1.1e-13 bounds
# them, rounded up to RTOL_F64.
ATOL_F64 = 1e-9
RTOL_F64 = 1e-12


def test_two_processes_equal_one(tmp_path):
    out, results = tmp_path / "ckpt", tmp_path / "results"
    results.mkdir()
    mp.spawn(_worker, args=(2, free_port(), str(out), str(results)), nprocs=2, join=True)

    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        ref_trainer, ref = make_trainer(DistEnv(), None)
        ref_hist = ref_trainer.fit().history
    finally:
        torch.set_default_dtype(default)
    for rank in (0, 1):
        hist = json.loads((results / f"rank{rank}.json").read_text())
        assert [r["step"] for r in hist] == [r["step"] for r in ref_hist]
        for key in ("total", "cont", "out", "stop", "diff", "grad_norm"):
            got, want = [r[key] for r in hist], [r[key] for r in ref_hist]
            assert got == pytest.approx(want, rel=RTOL_F64, abs=0), key
        params = load_file(str(results / f"rank{rank}.safetensors"))
        for n, p in ref.named_parameters():
            assert params[n].dtype == torch.float64, n
            torch.testing.assert_close(params[n], p.detach(), rtol=0, atol=ATOL_F64)
    p0, p1 = (load_file(str(results / f"rank{r}.safetensors")) for r in (0, 1))
    assert all(torch.equal(p0[n], p1[n]) for n in p0)                # DDP keeps the replicas equal
    ckpt = load_file(str(out / "full" / "model.safetensors"))        # written by rank 0 only
    assert all(torch.equal(ckpt[n], p0[n]) for n in p0)
    assert json.loads((out / "full" / "trainer.json").read_text())["step"] == TRAIN["steps"]
    for r in (0, 1):                          # resuming continues to the uninterrupted result
        resumed = load_file(str(results / f"resumed{r}.safetensors"))
        assert all(torch.equal(resumed[n], p0[n]) for n in p0)


# --- train(procs=2): the command line's data-parallel run ---------------------------------------

TINY_PC = dict(hidden_size=32, num_layers=1, num_heads=2)


def test_train_on_two_processes_writes_the_run_and_matches_one_process(tmp_path):
    from unildr_lab import runs
    from unildr_lab.checkpoint import load_model

    kw = dict(steps=3, progress=False, model_overrides=TINY_PC, batch_size=4, log_every=1)
    two = runs.train("pointer-chase", "unildr", 5, tmp_path / "two", procs=2, eval_n=8, **kw)
    metrics = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert metrics["procs"] == 2 and metrics["steps"] == 3 and metrics["evals"][0]["n"] == 8
    assert json.loads((tmp_path / "two" / "config.json").read_text())["procs"] == 2
    saved, _ = load_model(tmp_path / "two")
    for (n, p), (_, q) in zip(two.named_parameters(), saved.named_parameters(), strict=True):
        assert torch.equal(p, q), n                          # the model returned is rank 0's
    # it trained: every parameter the loss reaches moved from its seeded initial value
    # (equality with one process holds for shards of equal token counts, tested above;
    # pointer-chase chains differ in length, so the shard means weigh tokens differently)
    from unildr_lab.runs import model_config
    from unildr_lab.tasks import get_task
    torch.manual_seed(5)
    init = UniLaDiR(model_config(get_task("pointer-chase"), "unildr", **TINY_PC))
    moved = [n for (n, p), (_, q) in zip(init.named_parameters(), two.named_parameters(), strict=True)
             if not torch.equal(p, q)]
    assert len(moved) > 0.9 * len(list(init.parameters()))


def test_train_on_two_processes_needs_a_folder_and_an_even_batch(tmp_path):
    from unildr_lab import runs

    with pytest.raises(ValueError, match="needs an output folder"):
        runs.train("pointer-chase", "unildr", 0, None, procs=2)
    with pytest.raises(ValueError, match="takes no 'on_eval'"):
        runs.train("pointer-chase", "unildr", 0, tmp_path, procs=2, on_eval=print)
    with pytest.raises(Exception, match="does not split evenly over 2"):
        runs.train("pointer-chase", "unildr", 0, tmp_path / "odd", procs=2, steps=1, batch_size=3,
                   progress=False, model_overrides=TINY_PC)
