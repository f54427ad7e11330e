"""The ``unildr-lab`` command line (docs/design.md#commands): train, evaluate, variants."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import __version__
from .seeds import HELD_OUT_SEED, held_out_seed


def _cmd_train(args) -> int:
    from .runs import train
    from .tasks import get_task

    out = Path(args.out)
    extra = {"batch_size": args.batch_size} if args.batch_size else {}
    if (args.task == "zebra-cot") != bool(args.data):
        raise SystemExit("--data PATH (a local Zebra-CoT Parquet file or folder) goes with --task zebra-cot")
    if args.skip_bad and args.task != "zebra-cot":
        raise SystemExit("--skip-bad (skip the rows the Zebra-CoT loader rejects) goes with --task zebra-cot")
    task = get_task(args.task, path=args.data, skip_bad=args.skip_bad) if args.data else None
    train(args.task, args.variant, args.seed, out, steps=args.steps, backbone=args.backbone,
          resume=args.resume, progress=not args.quiet, eval_n=args.eval_n, janus_path=args.janus_path,
          task=task, procs=args.procs, **extra)
    metrics = json.loads((out / "metrics.json").read_text())
    last = metrics["history"][-1] if metrics["history"] else {}
    on = f" on {args.procs} processes" if args.procs > 1 else ""
    print(f"trained {args.task}/{args.variant} seed {args.seed}: {metrics['steps']} steps in "
          f"{metrics['train_seconds']:.1f} s{on}, final loss {last.get('total', float('nan')):.4f} -> {out}")
    return 0


def _cmd_evaluate(args) -> int:
    from .checkpoint import write_json
    from .runs import load_run

    settings = dict(args.set or [])
    model, task, cfg_json = load_run(Path(args.checkpoint), **settings)
    if args.intervention != "intact" and not model.cfg.reasoning:
        # a model without a chain would report its intact accuracy under every intervention
        raise ValueError(f"--intervention {args.intervention} needs a latent chain, but "
                         f"{args.checkpoint} is a {cfg_json.get('variant', 'direct')!r} model "
                         "(reasoning=False); use --intervention intact")
    data_seed = args.data_seed if args.data_seed is not None else held_out_seed(cfg_json.get("seed", 0))
    res = task.evaluate(model, n=args.n, data_seed=data_seed, intervention=args.intervention,
                        progress=not args.quiet)
    res = {"checkpoint": str(args.checkpoint), "task": task.name,
           "variant": cfg_json.get("variant"), "train_seed": cfg_json.get("seed"),
           **({"settings": settings} if settings else {}), **res}
    shown = {k: v for k, v in res.items() if k not in ("correct",)}
    print(json.dumps(shown, indent=2))
    if args.json:
        write_json(Path(args.json), res)
    return 0


def _cmd_diagnose(args) -> int:
    from .checkpoint import write_json
    from .diagnose import chain_diagnostics
    from .runs import load_run

    model, task, cfg_json = load_run(Path(args.checkpoint))
    data_seed = args.data_seed if args.data_seed is not None else held_out_seed(cfg_json.get("seed", 0))
    res = chain_diagnostics(model, task, n=args.n, data_seed=data_seed)
    res = {"checkpoint": str(args.checkpoint), **res}
    print(json.dumps(res, indent=2))
    if args.json:
        write_json(Path(args.json), res)
    return 0


def _cmd_variants(args) -> int:
    from .variants import VARIANTS

    width = max(len(",".join(v.tasks)) for v in VARIANTS.values())
    for v in VARIANTS.values():
        print(f"{v.name:24s} {v.analysis:10s} {','.join(v.tasks):{width}s} {v.summary}")
    return 0


def _regenerate_docs(out: Path) -> None:
    """After ``reproduce`` wrote the repository's own ``figures/``: the README's and
    ``docs/``'s generated tables follow (:mod:`unildr_lab.docs_gen`)."""
    from . import docs_gen

    if Path(out).resolve() == (docs_gen.ROOT / docs_gen.RESULTS_JSON).parent:
        for path in docs_gen.write():
            print(f"reproduce: updated {path}")


def _rewrite_results(flag: str, out: Path, write, summary) -> int:
    """``reproduce --report`` / ``--merge``: rewrite ``out`` from stored results (no training),
    then the generated docs; a missing or mismatched results file is exit status 2."""
    try:
        res = write()
    except (FileNotFoundError, ValueError) as err:
        print(f"reproduce {flag}: {err}", file=sys.stderr)
        return 2
    print(f"reproduce {flag}: {summary(res)}")
    _regenerate_docs(out)
    return 0


def _cmd_reproduce(args) -> int:
    from dataclasses import replace

    from .analyses import merge, report
    from .reproduce import FULL, QUICK, reproduce

    out = Path(args.out)
    if args.merge:
        cmd = f"unildr-lab reproduce --merge {' '.join(args.merge)} --out {args.out}"

        def merged(res):
            tasks = ", ".join(res["meta"]["plan"]["tasks"])
            return f"{len(res['rows'])} rows of {tasks} -> {out}/results.json, results.csv, RESULTS.md"
        sources = [Path(m) for m in args.merge]
        return _rewrite_results("--merge", out, lambda: merge(sources, out, command=cmd), merged)
    if args.report:
        return _rewrite_results("--report", out, lambda: report(out),
                                lambda res: f"{len(res['rows'])} rows of {out}/results.json -> "
                                            f"{out}/RESULTS.md and the figures")
    plan = QUICK if args.quick else FULL
    if args.tasks:
        plan = replace(plan, tasks=tuple(args.tasks))
    if args.analyses:
        plan = replace(plan, analyses=tuple(args.analyses))
    if args.seeds:
        plan = replace(plan, seeds=tuple(args.seeds))
    cmd = "unildr-lab " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["reproduce"] else "unildr-lab reproduce"
    res = reproduce(plan, Path(args.runs), Path(args.out), jobs=args.jobs, progress=not args.quiet,
                    command=cmd)
    print(f"reproduce: {len(res['rows'])} rows in {res['meta']['wall_seconds']:.0f} s -> "
          f"{args.out}/results.json, results.csv, RESULTS.md")
    _regenerate_docs(Path(args.out))
    return 0


def _count(minimum: int):
    """An argparse type: an integer >= ``minimum`` (so '--n 0' is an error, not a crash)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    return parse


def _setting(text: str) -> tuple[str, object]:
    """An argparse type: ``FIELD=V``, the value read as JSON where it parses (``5``, ``0.5``)."""
    field, eq, value = text.partition("=")
    if not eq or not field:
        raise argparse.ArgumentTypeError(f"expected FIELD=V, got {text!r}")
    try:
        return field, json.loads(value)
    except json.JSONDecodeError:
        return field, value


def build_parser() -> argparse.ArgumentParser:
    from .tasks import TASKS, TOYS
    from .train import INFERENCE_SETTINGS
    from .variants import INTERVENTIONS, VARIANTS

    p = argparse.ArgumentParser(prog="unildr-lab", description=__doc__)
    p.add_argument("--version", action="version", version=f"unildr-lab {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser("train", help="train one task x variant x seed")
    t.add_argument("--task", default="pointer-chase", choices=TASKS)
    t.add_argument("--data", default=None,
                   help="zebra-cot: a local Parquet file or folder in the Zebra-CoT layout")
    t.add_argument("--skip-bad", action="store_true",
                   help="zebra-cot: skip the rows the loader rejects (printed, counted per reason)")
    t.add_argument("--variant", default="unildr", choices=sorted(VARIANTS))
    t.add_argument("--backbone", default="tiny", choices=("tiny", "janus-tiny", "janus"))
    t.add_argument("--janus-path", default=None,
                   help="local Janus-Pro checkpoint folder (with --backbone janus); never downloaded")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=_count(1), default=None, help="training steps (default: the task preset)")
    t.add_argument("--batch-size", type=_count(1), default=None,
                   help="examples per step (default: the task preset)")
    t.add_argument("--out", required=True, help="output folder")
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    t.add_argument("--eval-n", type=_count(0), default=0, help="evaluate on N held-out examples at the end")
    t.add_argument("--procs", type=_count(1), default=1,
                   help="train data parallel in N local processes of one thread each (gloo, 127.0.0.1)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("evaluate", help="evaluate a checkpoint; prints and writes JSON")
    e.add_argument("checkpoint")
    e.add_argument("--data-seed", type=int, default=None,
                   help=f"seed of the evaluation data (default {HELD_OUT_SEED} + train seed; "
                        "never a training seed)")
    e.add_argument("--n", type=_count(1), default=500, help="number of held-out examples")
    e.add_argument("--intervention", default="intact", choices=INTERVENTIONS)
    e.add_argument("--json", default=None, help="write the results to this JSON file")
    e.add_argument("--set", type=_setting, action="append", metavar="FIELD=V",
                   help="evaluate with another inference setting (repeatable): "
                        + ", ".join(INFERENCE_SETTINGS))
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_evaluate)

    d = sub.add_parser("diagnose", help="teacher vs generated chain, block by block (text tasks)")
    d.add_argument("checkpoint")
    d.add_argument("--data-seed", type=int, default=None, help=f"default {HELD_OUT_SEED} + train seed")
    d.add_argument("--n", type=_count(1), default=200)
    d.add_argument("--json", default=None)
    d.set_defaults(func=_cmd_diagnose)

    from .analyses import ANALYSES

    r = sub.add_parser("reproduce", help="train and evaluate every ablation, 3 seeds; write figures/")
    r.add_argument("--quick", action="store_true", help="a small version: 1 seed, short training")
    r.add_argument("--jobs", type=_count(1), default=1, help="runs trained in parallel processes")
    r.add_argument("--tasks", nargs="+", choices=TOYS, default=None)
    r.add_argument("--analyses", nargs="+", choices=list(ANALYSES), default=None)
    r.add_argument("--seeds", nargs="+", type=int, default=None)
    r.add_argument("--runs", default="runs/reproduce", help="folder of the run checkpoints (resumable)")
    r.add_argument("--out", default="figures", help="folder of results.* , RESULTS.md and the figures")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--report", action="store_true",
                   help="only rewrite RESULTS.md and the figures from --out/results.json")
    r.add_argument("--merge", nargs="+", metavar="DIR", default=None,
                   help="join the results.json of DIRs (each covering other tasks) into --out")
    r.set_defaults(func=_cmd_reproduce)

    v = sub.add_parser("variants", help="list the named variants (ablation presets)")
    v.set_defaults(func=_cmd_variants)
    return p


def main(argv: list[str] | None = None) -> int:
    from .threads import set_default
    set_default()            # one thread for the tiny models unless UNILDR_THREADS / OMP_NUM_THREADS
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"unildr-lab {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
