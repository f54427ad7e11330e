"""The trainer (unildr_lab.train) and one training run (unildr_lab.runs.train) on pointer-chase
with a tiny model: the learning-rate schedule, gradient clipping, bf16, periodic evaluation, the
files a run writes (atomically), seeding, and ``--resume`` giving the uninterrupted result
(docs/design.md#what-counts-as-working)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from unildr_lab import runs
from unildr_lab.seeds import held_out_seed
from unildr_lab.tasks.pointer_chase import PointerChase
from unildr_lab.train import TrainConfig, Trainer, adamw, lr_at

TINY = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2)
RUN_FILES = {"config.json", "metrics.json", "model.safetensors", "trainer.json", "trainer.safetensors"}
LOSS_KEYS = {"cont", "out", "stop", "diff", "total"}
EVAL_KEYS = {"accuracy", "n", "by_hops", "mean_blocks", "stop_correct", "step"}


def run(out: Path | None, seed: int = 0, variant: str = "unildr", **kw):
    """A 6-step pointer-chase run of the tiny model on batches of 4."""
    kw = {"steps": 6, "progress": False, "model_overrides": TINY, "batch_size": 4, **kw}
    return runs.train("pointer-chase", variant, seed, out, **kw)


def tensors(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def assert_same_tensors(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def without_seconds(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


# --- the learning-rate schedule -------------------------------------------------------------

def test_lr_warms_up_linearly_then_decays_by_cosine_to_the_floor():
    cfg = TrainConfig(steps=100, lr=2.0, warmup_frac=0.1, min_lr_frac=0.1, progress=False)
    # warm-up over int(0.1 * 100) = 10 steps: lr * (step + 1) / 10
    assert lr_at(cfg, 0) == pytest.approx(0.2)
    assert lr_at(cfg, 4) == pytest.approx(1.0)
    assert lr_at(cfg, 9) == pytest.approx(2.0)
    # cosine from lr at step 10 to 0.1 * lr at step 100: floor + (lr - floor) (1 + cos(pi p)) / 2
    assert lr_at(cfg, 10) == pytest.approx(2.0)
    assert lr_at(cfg, 55) == pytest.approx(0.2 + 0.9 * 1.0)                  # p = 1/2
    assert lr_at(cfg, 40) == pytest.approx(0.2 + 0.9 * (1 + math.cos(math.pi / 3)))
    assert lr_at(cfg, 100) == pytest.approx(0.2)
    lrs = [lr_at(cfg, s) for s in range(100)]
    assert all(a < b for a, b in zip(lrs[:9], lrs[1:10], strict=True))
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:], strict=False))
    assert min(lrs[10:]) > 0.2                                               # never below the floor


def test_lr_without_warmup_starts_at_lr_and_decays_to_zero_by_default():
    cfg = TrainConfig(steps=10, lr=1e-3, warmup_frac=0.0, progress=False)
    assert lr_at(cfg, 0) == pytest.approx(1e-3)
    assert lr_at(cfg, 5) == pytest.approx(0.5e-3)
    assert lr_at(cfg, 10) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kw,match", [(dict(steps=0), "steps and batch_size"),
                                      (dict(batch_size=0), "steps and batch_size"),
                                      (dict(warmup_frac=1.0), "warmup_frac")])
def test_train_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kw)


# --- the trainer on a model it knows nothing about ----------------------------------------------

@dataclass
class Terms:
    total: torch.Tensor

    def floats(self) -> dict[str, float]:
        return {"total": float(self.total.detach())}


def linear_trainer(clip: float, steps: int = 4) -> tuple[Trainer, list[tuple[float, float]]]:
    """A linear model on inputs of size ~1e3, so the raw gradient norm is far above 1; records,
    at each optimizer step, the gradient norm the optimizer sees and its learning rate."""
    torch.manual_seed(0)
    model = torch.nn.Linear(8, 1)
    cfg = TrainConfig(steps=steps, lr=1e-2, warmup_frac=0.5, clip=clip, log_every=1, progress=False)

    def batch_fn(step):
        g = torch.Generator().manual_seed(step)
        return 1e3 * torch.randn(16, 8, generator=g), torch.randn(16, 1, generator=g)

    def loss_fn(m, batch, step):
        x, y = batch
        return Terms(((m(x) - y) ** 2).mean())

    trainer = Trainer(model, cfg, batch_fn, loss_fn)
    seen: list[tuple[float, float]] = []

    def pre_step(opt, args, kwargs):
        norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in model.parameters()]))
        seen.append((float(norm), opt.param_groups[0]["lr"]))

    trainer.opt.register_step_pre_hook(pre_step)
    return trainer, seen


def test_gradients_are_clipped_before_the_optimizer_step():
    trainer, seen = linear_trainer(clip=1.0)
    hist = trainer.fit().history
    assert len(seen) == len(hist) == 4
    for row, (norm, _) in zip(hist, seen, strict=True):
        assert row["grad_norm"] > 100.0                   # the log keeps the norm before clipping
        # the optimizer sees it clipped to 1: both norms sum 9 float32 squares (<= 9 u = 5e-7
        # relative each) and the clip scales by 1 / (norm + 1e-6) with norm > 100: |norm - 1|
        # <= 2e-6 on any processor; unclipped it would be > 100
        assert norm == pytest.approx(1.0, rel=1e-4)


def test_clip_is_a_threshold_not_a_rescale():
    trainer, seen = linear_trainer(clip=1e12)
    hist = trainer.fit().history
    for row, (norm, _) in zip(hist, seen, strict=True):     # two float32 norms of the same 9
        assert norm == pytest.approx(row["grad_norm"], rel=1e-5)   # numbers: <= 2 * 9 u = 1.1e-6


def test_each_step_uses_the_scheduled_lr():
    trainer, seen = linear_trainer(clip=1.0)
    hist = trainer.fit().history
    assert [lr for _, lr in seen] == pytest.approx([lr_at(trainer.cfg, s) for s in range(4)])
    assert [r["lr"] for r in hist] == pytest.approx([lr for _, lr in seen])
    assert [r["step"] for r in hist] == [0, 1, 2, 3]


# --- one run ------------------------------------------------------------------------------------

def test_a_run_writes_weights_config_and_metrics(tmp_path):
    model = run(tmp_path, log_every=1)
    assert {p.name for p in tmp_path.iterdir()} == RUN_FILES
    assert_same_tensors(tensors(tmp_path / "model.safetensors"),
                        {k: v.contiguous() for k, v in model.state_dict().items()})
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert (cfg["task"], cfg["variant"], cfg["seed"], cfg["step"]) == ("pointer-chase", "unildr", 0, 6)
    assert {k: cfg["model"][k] for k in TINY} == TINY
    assert cfg["train"]["steps"] == 6 and cfg["train"]["batch_size"] == 4
    assert cfg["task_config"]["grid"] == PointerChase().cfg.grid
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert {"task", "variant", "seed", "steps", "train_seconds", "wall_seconds", "history",
            "evals"} <= metrics.keys()
    assert (metrics["task"], metrics["variant"], metrics["seed"], metrics["steps"]) == \
        ("pointer-chase", "unildr", 0, 6)
    assert metrics["evals"] == []
    hist = metrics["history"]
    assert [r["step"] for r in hist] == list(range(6))
    for r in hist:
        assert LOSS_KEYS | {"lr", "grad_norm"} <= r.keys()
        assert all(math.isfinite(r[k]) and r[k] >= 0 for k in LOSS_KEYS)
        assert r["lr"] == pytest.approx(lr_at(TrainConfig(**cfg["train"]), r["step"]))
    assert hist[0]["diff"] > 0 and hist[0]["cont"] > 0      # the latent losses are trained too
    loaded, task, cfg_json = runs.load_run(tmp_path)
    assert task.name == "pointer-chase" and cfg_json["step"] == 6
    assert_same_tensors(loaded.state_dict(), model.state_dict())


def test_load_run_names_a_config_without_a_task_or_with_an_unknown_task_field(tmp_path):
    from unildr_lab.checkpoint import CheckpointError
    run(tmp_path)
    cfg_path = tmp_path / "config.json"
    good = json.loads(cfg_path.read_text())
    cfg_path.write_text(json.dumps({k: v for k, v in good.items() if k != "task"}))
    with pytest.raises(CheckpointError, match=r"config.json names no 'task'"):
        runs.load_run(tmp_path)
    cfg_path.write_text(json.dumps({**good, "task_config": {**good["task_config"], "maze_size": 3}}))
    with pytest.raises(CheckpointError, match=r"task_config does not fit task 'pointer-chase'.*maze_size"):
        runs.load_run(tmp_path)


def test_on_eval_sees_each_periodic_evaluation():
    seen = []
    run(None, steps=4, eval_n=2, eval_every=2, on_eval=lambda t: seen.append(dict(t.result.evals[-1])))
    assert [r["step"] for r in seen] == [2, 4] and all("accuracy" in r for r in seen)


def test_history_logs_every_log_every_steps_and_the_last(tmp_path):
    run(tmp_path, log_every=4)
    hist = json.loads((tmp_path / "metrics.json").read_text())["history"]
    assert [r["step"] for r in hist] == [0, 4, 5]


def test_no_temporary_files_are_left_behind(tmp_path):
    run(tmp_path, ckpt_every=2)                          # three periodic saves and a final one
    names = {p.name for p in tmp_path.iterdir()}
    assert names == RUN_FILES
    assert not [n for n in names if n.startswith(".") or n.endswith(".tmp")]


def test_the_trainer_runs_the_fused_adamw(monkeypatch):
    made = []
    real = torch.optim.AdamW

    def spy(*a, **k):
        made.append((k.get("fused"), k.get("betas")))
        return real(*a, **k)

    monkeypatch.setattr(torch.optim, "AdamW", spy)
    run(None, weight_decay=0.01)
    assert made == [(True, (0.9, 0.95))]


def adamw_float64(w, grads, lr, wd, betas, eps=1e-8):
    """AdamW (decoupled weight decay, bias-corrected moments) written out in float64."""
    w, m, v = w.double(), torch.zeros_like(w, dtype=torch.float64), torch.zeros_like(w, dtype=torch.float64)
    for k, g in enumerate(grads, start=1):
        g = g.double()
        w = w * (1 - lr * wd)
        m = betas[0] * m + (1 - betas[0]) * g
        v = betas[1] * v + (1 - betas[1]) * g * g
        w = w - lr * (m / (1 - betas[0] ** k)) / ((v / (1 - betas[1] ** k)).sqrt() + eps)
    return w


def test_the_fused_adamw_is_adamw_to_float32_rounding():
    """The trainer's optimizer against AdamW in float64, five steps on fixed gradients.

    The bound is float32's (u = 2^-24 per operation). Gradients of one sign per element keep
    the moments sums of positive terms, so after step k each carries at most (k + 2) roundings
    (relative) and the ratio m^ / (sqrt(v^) + eps), at most 1 in size, about 3k + 6; the decay
    and the subtraction round |w| twice. Summed over the steps, with a factor 2 for the
    operations this count lumps together."""
    torch.manual_seed(0)
    lr, wd, K = 1e-2, 0.1, 5
    w0 = torch.randn(4096) * 2
    sign = torch.randn(4096).sign()
    grads = [sign * (torch.rand(4096) + 0.1) for _ in range(K)]
    p = torch.nn.Parameter(w0.clone())
    opt = adamw([p], lr, wd)
    for g in grads:
        p.grad = g.clone()
        opt.step()
    ref = adamw_float64(w0, grads, lr, wd, (0.9, 0.95))
    u = 2.0 ** -24
    bound = 2 * u * sum(lr * (3 * k + 6) + 2 * ref.abs().max().item() for k in range(1, K + 1))
    err = (p.detach().double() - ref).abs().max().item()
    assert err <= bound, (err, bound)
    assert (p.detach().double() - w0.double()).abs().min().item() > 100 * bound   # the steps moved w


def test_same_seed_same_weights_other_seed_other_weights():
    a, b, c = run(None, seed=0), run(None, seed=0), run(None, seed=1)
    assert_same_tensors(a.state_dict(), b.state_dict())
    assert any(not torch.equal(a.state_dict()[k], c.state_dict()[k]) for k in a.state_dict())


def test_bf16_autocast_gives_finite_losses_that_differ_from_fp32(tmp_path):
    run(tmp_path / "bf16", steps=2, bf16=True, log_every=1)
    run(tmp_path / "fp32", steps=2, log_every=1)
    bf16, fp32 = (json.loads((tmp_path / d / "metrics.json").read_text())["history"]
                  for d in ("bf16", "fp32"))
    assert all(math.isfinite(r[k]) for r in bf16 for k in LOSS_KEYS | {"grad_norm"})
    assert [r["total"] for r in bf16] != [r["total"] for r in fp32]      # autocast really ran
    # step 0, same weights and batch: the gap is bf16's rounding of the matmul operands (2^-9
    # relative each, round-to-nearest on every processor; the products accumulate in float32),
    # ~10 roundings on the loss's path: <= 2e-2 even if all add up; measured 1e-4 - 1.6e-3 over
    # seeds 0-2. A loss computed in bf16 or a wrong cast back is off by far more than 5 %.
    assert bf16[0]["total"] == pytest.approx(fp32[0]["total"], rel=0.05)
    w = tensors(tmp_path / "bf16" / "model.safetensors")
    assert all(v.dtype == torch.float32 for v in w.values())               # weights stay fp32


def test_periodic_evaluation_is_recorded_once_per_period(tmp_path):
    run(tmp_path, eval_n=4, eval_every=2)
    evals = json.loads((tmp_path / "metrics.json").read_text())["evals"]
    assert [e["step"] for e in evals] == [2, 4, 6]        # the final one is not repeated
    for e in evals:
        assert EVAL_KEYS <= e.keys() and "correct" not in e
        assert e["n"] == 4 and sum(e["n_by_hops"].values()) == 4
        assert 0 <= e["accuracy"] <= 1 and 0 <= e["stop_correct"] <= 1
        assert e["data_seed"] == held_out_seed(0)        # held-out data, never a training seed


def test_periodic_evaluation_leaves_the_training_as_it_was(tmp_path):
    """An evaluation may draw from the global RNG (a sampler's noise); the trainer restores
    it, so a run with periodic evaluations ends with the same weights as one without."""
    task = PointerChase()
    evaluate = task.evaluate

    def drawing(*a, **k):
        torch.rand(8)                                     # as a sampler without a generator
        return evaluate(*a, **k)

    task.evaluate = drawing
    run(tmp_path / "plain")
    run(tmp_path / "evaluated", eval_n=4, eval_every=2, task=task)
    assert_same_tensors(tensors(tmp_path / "plain" / "model.safetensors"),
                        tensors(tmp_path / "evaluated" / "model.safetensors"))


def test_evaluation_only_at_the_end_without_eval_every(tmp_path):
    run(tmp_path, eval_n=3)
    evals = json.loads((tmp_path / "metrics.json").read_text())["evals"]
    assert [(e["step"], e["n"]) for e in evals] == [(6, 3)]


# --- resume -------------------------------------------------------------------------------------

def recording_task(calls: list[int]) -> PointerChase:
    """pointer-chase whose ``batch`` records the steps it is asked for."""
    task = PointerChase()
    batch = task.batch

    def recorded(step, batch_size, seed):
        calls.append(step)
        return batch(step, batch_size, seed)

    task.batch = recorded
    return task


def test_resume_gives_the_uninterrupted_result(tmp_path):
    kw = dict(log_every=1, eval_n=4, eval_every=3)
    full, part = tmp_path / "full", tmp_path / "resumed"
    run(full, **kw)
    first, second = [], []
    run(part, stop_at=3, task=recording_task(first), **kw)        # interrupted after 3 steps ...
    state = json.loads((part / "trainer.json").read_text())
    assert state["step"] == 3 and json.loads((part / "config.json").read_text())["step"] == 3
    run(part, resume=True, task=recording_task(second), **kw)     # ... and continued
    assert (first, second) == ([0, 1, 2], [3, 4, 5])              # no step is trained twice
    for name in ("model.safetensors", "trainer.safetensors"):    # weights, moments and RNG state
        assert_same_tensors(tensors(part / name), tensors(full / name))
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (full, part))
    assert a["steps"] == b["steps"] == 6
    assert a["history"] == b["history"]
    assert without_seconds(a["evals"]) == without_seconds(b["evals"])
    assert [e["step"] for e in b["evals"]] == [3, 6]


def test_resume_without_a_checkpoint_is_a_fresh_run(tmp_path):
    run(tmp_path / "fresh")
    run(tmp_path / "resumed", resume=True)
    assert_same_tensors(tensors(tmp_path / "fresh" / "model.safetensors"),
                        tensors(tmp_path / "resumed" / "model.safetensors"))


def test_resuming_a_finished_run_trains_nothing_more(tmp_path):
    run(tmp_path, eval_n=2)
    before = tensors(tmp_path / "model.safetensors")
    calls: list[int] = []
    run(tmp_path, resume=True, eval_n=2, task=recording_task(calls))
    assert calls == []
    assert_same_tensors(tensors(tmp_path / "model.safetensors"), before)
    assert len(json.loads((tmp_path / "metrics.json").read_text())["evals"]) == 1


@pytest.mark.parametrize("variant,observation", [("direct", "decision"), ("unildr", "reasoning")])
def test_a_tabletop_run_trains_on_the_observation_time_of_its_policy(tmp_path, variant, observation):
    # direct acts from x at decision time; the latent policy reasons from x at the reasoning update
    from unildr_lab.tasks import get_task

    task = get_task("tabletop", demos_per_family=2, max_steps=(6, 6, 6))
    runs.train("tabletop", variant, 0, tmp_path, steps=1, progress=False, task=task, batch_size=2,
               model_overrides=dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2))
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["task_config"]["observation"] == observation
    _, loaded, _ = runs.load_run(tmp_path)
    assert loaded.cfg.observation == observation


def test_a_field_added_later_is_compared_with_the_value_older_runs_had():
    # a config.json written before a field existed is not "anything goes" for that field: older
    # runs all trained with ADDED_FIELDS' value, so a run with another value is a difference
    from unildr_lab.train import ADDED_FIELDS, run_config_diffs

    (key, fields), = ADDED_FIELDS.items()
    name, before = next(iter(fields.items()))
    old_run = {key: {"relay_hops": 3}}
    assert run_config_diffs(old_run, {key: {"relay_hops": 3, name: before}}) == []
    want = [f"{key}.{name}: {before!r} -> [500, 500]"]
    assert run_config_diffs(old_run, {key: {"relay_hops": 3, name: [500, 500]}}) == want
    staged = {key: {"relay_hops": 3, name: [500, 500]}}
    assert run_config_diffs(staged, staged) == []
    assert run_config_diffs(old_run, {key: {"relay_hops": 3, "another_new_field": 1}}) == []
