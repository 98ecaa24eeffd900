"""Command line: `python -m sdrgain train|train-paper|validate|validate-paper|fixtures|evaluate|compare ...`
(run from trainer/).

`train` makes the default model (whole-pose network, wholepose.py); `train-paper` the paper's
separated generators (train.py)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from . import data as D
from . import masks as M
from . import transforms as T
from .model import Served
from .train import DEFAULT_MIX, Sampler, TrainConfig, train

REPO = Path(__file__).resolve().parents[2]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "person_keypoints_train2017.json.gz"
DEFAULT_MODEL = REPO / "models" / "sdr-gain-coco"
PAPER_MODEL = REPO / "models" / "sdr-gain-paper"
DEFAULT_FIXTURES = REPO / "tests" / "fixtures" / "golden.json"
PAPER_FIXTURES = REPO / "tests" / "fixtures" / "golden-paper.json"

# The served model's settings where they differ from the paper's defaults (see MODEL_CARD.md).
SERVED = {"iterations": 40000, "batch_size": 512, "l1_reduction": "mean", "hidden_weight": 30.0,
          "hidden_loss": "euclidean",
          "adversarial_weight": 0.1, "lr_final": 0.05, "flip": 0.5,
          "mix": {"keypoint": 0.7, "real": 0.2, "legs": 0.05, "arm": 0.05}}
SERVED_HIDDEN = {"head": 32, "body": 64}


def add_train_options(ap: argparse.ArgumentParser) -> None:
    """One option per TrainConfig field, defaulting to the paper's value."""
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("part", "mix"):
            continue
        default = f.default
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            ap.add_argument(flag, type=lambda v: v.lower() in ("1", "true", "yes"), default=default,
                            help=f"default {default!r}")
        elif f.name == "residual":
            ap.add_argument(flag, choices=["auto", "yes", "no"], default="auto",
                            help="residual sum of layers 4 and 8 (auto: head no, body yes)")
        else:
            ap.add_argument(flag, type=type(default), default=default, help=f"default {default!r}")
    ap.add_argument("--mix", default=",".join(f"{k}={v}" for k, v in DEFAULT_MIX.items()),
                    help="mask mixture weights for --mask mixture, e.g. keypoint=0.4,real=0.4,legs=0.1,arm=0.1")
    for part in ("head", "body"):
        ap.add_argument(f"--hidden-{part}", type=int, default=0, help=f"hidden width of the {part} (0: --hidden)")
    ap.add_argument("--served", action="store_true",
                    help=f"start from the shipped model's settings ({SERVED}, hidden {SERVED_HIDDEN}); "
                         "options given explicitly still win")


def parse_mix(text: str) -> dict:
    """'a=0.4,b=0.6' -> {'a': 0.4, 'b': 0.6}."""
    try:
        return {k: float(v) for k, v in (kv.split("=") for kv in text.split(","))}
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected kind=weight,..., got {text!r}") from e


def add_whole_options(ap: argparse.ArgumentParser, prefix: str = "", defaults: dict | None = None) -> None:
    """One option per WholeConfig field (`--<prefix><field>`), defaulting to the class's value
    or to `defaults`."""
    from .wholepose import WholeConfig

    base = WholeConfig(**(defaults or {}))
    for f in dataclasses.fields(WholeConfig):
        default = getattr(base, f.name)
        flag = f"--{prefix}{f.name.replace('_', '-')}"
        dest = f"{prefix.replace('-', '_')}{f.name}"
        if isinstance(default, bool):
            ap.add_argument(flag, dest=dest, type=lambda v: v.lower() in ("1", "true", "yes"), default=default,
                            help=f"default {default!r}")
        elif isinstance(default, dict):
            ap.add_argument(flag, dest=dest, type=parse_mix, default=dict(default),
                            help="training row kinds and weights, default " +
                                 ",".join(f"{k}={v}" for k, v in default.items()))
        elif isinstance(default, tuple):
            ap.add_argument(flag, dest=dest, type=lambda v: tuple(float(x) for x in v.split(",")), default=default,
                            help=f"two numbers 'lo,hi', default {','.join(map(str, default))}")
        else:
            ap.add_argument(flag, dest=dest, type=type(default), default=default, help=f"default {default!r}")


def share(text: str) -> float:
    """A share in (0, 1] (argparse type)."""
    v = float(text)
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"a share must be in (0, 1], not {text}")
    return v


def whole_config(args, prefix: str = ""):
    from .wholepose import WholeConfig

    return WholeConfig(**{f.name: getattr(args, f"{prefix}{f.name}") for f in dataclasses.fields(WholeConfig)})


def served_defaults() -> dict:
    """The shipped model's settings as option defaults (what --served switches to)."""
    return {**{k: v for k, v in SERVED.items() if k != "mix"},
            "mix": ",".join(f"{k}={v}" for k, v in SERVED["mix"].items()),
            **{f"hidden_{part}": h for part, h in SERVED_HIDDEN.items()}}


def config_from(args, part: str) -> TrainConfig:
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
              if f.name not in ("part", "mix", "residual")}
    values["mix"] = {k: float(v) for k, v in (kv.split("=") for kv in args.mix.split(","))}
    if getattr(args, f"hidden_{part}"):
        values["hidden"] = getattr(args, f"hidden_{part}")
    residual = {"auto": None, "yes": True, "no": False}[args.residual]
    return TrainConfig(part=part, residual=residual, **values)


def load_split(path: Path, seed: int):
    poses = D.load_coco(path)
    train_idx, test_idx = D.split(poses, seed)
    return poses, train_idx, test_idx


# The shipped whole-pose model (MODEL_CARD.md): one network within the serving budget, trained
# long. A wide teacher distilled into it (--teacher-steps N --distill 1) measured no better on the
# validation persons than the same steps spent on the student itself, so the default has none.
# 200,000 steps before the box rather than 100,000: 0.987-1.002x the error on the validation
# persons at the same serving cost, for 28 of the 30 training minutes on the reference VM.
TEACHER = {"hidden": 1024, "layers": 3, "steps": 0, "lr": 1e-3, "rotate": False, "threads": 2}
STUDENT = {"hidden": 160, "layers": 4, "residual": True, "steps": 200000, "jitter": 0.005, "rotate": False,
           "box": True, "box_steps": 20000, "box_lr": 1e-3, "threads": 2}


def fit_split(args):
    """(all poses, train indices, test indices, fit set, validation set): the validation set is
    a seeded share of the training split's images, never trained on (calibration, choices)."""
    poses, tr, te = load_split(args.data, args.split_seed)
    train_set = poses.subset(tr)
    fit_idx, val_idx = D.split(train_set, args.val_seed, args.val_fraction)
    return poses, tr, te, train_set.subset(fit_idx), train_set.subset(val_idx)


def train_whole(fit, teacher_cfg, student_cfg, quiet: bool = False):
    """Teacher (when it has steps) then student on the fit persons; returns (student, records)."""
    from . import wholepose as W

    say = None if quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    records, teacher = {}, None
    if teacher_cfg.steps > 0 and teacher_cfg.rotate != student_cfg.rotate:
        raise SystemExit("the teacher and the student must share one frame (--rotate, --teacher-rotate)")
    if teacher_cfg.steps > 0:
        if say:
            say(f"teacher: {teacher_cfg.hidden} x {teacher_cfg.layers}, {teacher_cfg.steps} steps")
        teacher, records["teacher"] = W.train(W.Sampler(fit.xy, fit.obs, fit.vis, teacher_cfg, W.part_of(teacher_cfg),
                                                        box=fit.box),
                                              teacher_cfg,
                                              log=say, log_every=5000)
    start = None
    if student_cfg.box and student_cfg.box_steps > 0:  # first without the box rows (WholeConfig.box_steps)
        first = dataclasses.replace(student_cfg, box=False, box_steps=0)
        if say:
            say(f"student: {first.hidden} x {first.layers}, {first.steps} steps without the box")
        start, records["student_before_box"] = W.train(W.Sampler(fit.xy, fit.obs, fit.vis, first, W.part_of(first)),
                                                       first, teacher=teacher, log=say, log_every=5000)
        student_cfg = dataclasses.replace(student_cfg, steps=student_cfg.box_steps, lr=student_cfg.box_lr,
                                          box_steps=0)
    if say:
        say(f"student: {student_cfg.hidden} x {student_cfg.layers}, {student_cfg.steps} steps"
            + (" with the box" if student_cfg.box else ""))
    student, records["student"] = W.train(W.Sampler(fit.xy, fit.obs, fit.vis, student_cfg, W.part_of(student_cfg),
                                                    box=fit.box),
                                          student_cfg,
                                          teacher=teacher, log=say, log_every=5000, start=start)
    return student, records


def total_steps(training: dict) -> int | None:
    """The optimisation steps behind a whole-pose model, from its manifest's `training`: the
    student's, with those before its box phase and those of the model it started from."""
    if "student" not in training:
        return None
    steps = training["student"].get("config", {}).get("steps") or 0
    steps += training.get("student_before_box", {}).get("config", {}).get("steps") or 0
    return steps + (training.get("init", {}).get("steps") or 0)


def cmd_train(args) -> int:
    """The default model: whole-pose network, calibrated radii, ONNX + manifest + fixtures."""
    from . import benchmarks as BM
    from . import export as E
    from . import fixtures as FX
    from . import wholepose as W

    t0 = time.time()
    poses, tr, te, fit, val = fit_split(args)
    tcfg, scfg = whole_config(args, "teacher_"), whole_config(args)
    print(f"{len(fit)} persons to fit, {len(val)} validation persons (calibration)", file=sys.stderr)
    student, records = train_whole(fit, tcfg, scfg, args.quiet)
    benches = BM.build(val, seed=args.val_seed + 1, repeat=2, box=scfg.box)
    part = W.part_of(scfg)
    factors, coverage = W.calibration_factors(student, benches, args.mirror_average, part)
    module = W.Exported(student, factors, args.mirror_average).eval()
    out = Path(args.out)
    path = out / "pose.onnx"
    E.export_whole(module, W.WHOLE.d, path)
    diff = E.parity_whole(module, path, W.WHOLE.d)
    if diff > 1e-5:
        raise SystemExit(f"{path}: onnxruntime and PyTorch differ by {diff:.2e} (> 1e-5)")
    network = {"architecture": "whole-pose mlp", "hidden": scfg.hidden, "layers": scfg.layers,
               "residual": scfg.residual, "mirror_average": args.mirror_average,
               "teacher": {"hidden": tcfg.hidden, "layers": tcfg.layers} if tcfg.steps > 0 else None}
    calibration = {"levels": list(W.LEVELS), "factors": factors.tolist(),
                   "method": "split conformal per keypoint on validation persons, every benchmark kind pooled",
                   "validation_coverage": coverage}
    entry = E.part_entry(part, path, network, {"calibration": calibration}, radius_levels=W.LEVELS, box=scfg.box)
    for rec in records.values():
        rec["final"] = rec["history"][-1] if rec["history"] else None
    (out / "train-whole.json").write_text(json.dumps(records, indent=1) + "\n")
    training = {k: {kk: vv for kk, vv in r.items() if kk != "history"} for k, r in records.items()}
    training["onnx_parity_max_abs"] = diff
    if scfg.init:  # what the network started from (a fine-tune)
        init = json.loads((Path(scfg.init) / "manifest.json").read_text())
        training["init"] = {"model": f"{init['model']['name']}@{init['model']['version']}",
                            "sha256": E.sha256(Path(scfg.init) / "pose.onnx"),
                            "steps": total_steps(init.get("training", {}))}
    data_info = {"source": Path(args.data).name, "sha256": D.sha256(args.data), "persons": len(poses),
                 "split": D.split_record(poses, tr, te, args.split_seed),
                 "validation": {"seed": args.val_seed, "fraction_of_training_images": args.val_fraction,
                                "persons": len(val)},
                 "selection": f"every fit person with >= {scfg.min_labelled} labelled keypoints",
                 "licence": "COCO annotations, CC BY 4.0, the COCO Consortium"}
    E.write_manifest_entries(out, args.name, args.version, [entry], training, data_info,
                             {"mode": "observed"})
    test_set = poses.subset(te)
    n = FX.write(out, Path(args.fixtures), test_set.xy, test_set.obs, M.real_patterns(test_set.obs),
                 n=args.fixture_cases, box=test_set.box)
    print(f"wrote {out}/manifest.json, {n} fixture cases to {args.fixtures} in {time.time() - t0:.0f} s; "
          f"validation coverage {coverage}", file=sys.stderr)
    return 0


def cmd_train_paper(args) -> int:
    from . import export as E
    from . import fixtures as FX

    t0 = time.time()
    poses, tr, te = load_split(args.data, args.split_seed)
    train_set, test_set = poses.subset(tr), poses.subset(te)
    patterns = M.real_patterns(train_set.obs)
    parts = T.default_parts()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = []
    for i, (name, p) in enumerate(parts.items()):
        pool = train_set.subset(train_set.complete(p.indices))
        print(f"{name}: {len(pool)} training persons with the part fully labelled", file=sys.stderr)
        tasks.append((p, config_from(args, name), pool.xy, patterns, out, not args.quiet, i))
    results = train_parts(tasks, args.jobs)
    records = {t[0].name: rec for t, (rec, _) in zip(tasks, results)}
    fill = results[-1][1].fill
    data_info = {"source": Path(args.data).name, "sha256": D.sha256(args.data),
                 "persons": len(poses), "split": D.split_record(poses, tr, te, args.split_seed),
                 "selection": "per part: training persons with every keypoint of the part labelled",
                 "licence": "COCO annotations, CC BY 4.0, the COCO Consortium"}
    E.write_manifest(out, args.name, args.version, parts, records, data_info, fill)
    n = FX.write(out, Path(args.fixtures), test_set.xy, test_set.obs, M.real_patterns(test_set.obs),
                 n=args.fixture_cases, box=test_set.box)
    print(f"wrote {out}/manifest.json, {n} fixture cases to {args.fixtures} in {time.time() - t0:.0f} s",
          file=sys.stderr)
    return 0


def train_parts(tasks: list, jobs: int = 0) -> list:
    """train_part for every task; the parts are independent and each trains on one thread, so
    with jobs > 1 (0: as many as cores) each part gets a process of its own."""
    jobs = max(1, min(jobs or (os.cpu_count() or 1), len(tasks)))
    if jobs == 1:
        return [train_part(t) for t in tasks]
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
        return list(ex.map(train_part, tasks))


def train_part(task) -> tuple[dict, Served]:
    """Train one part's generator and, when out is a directory, export and check it there;
    returns the training record (without its history when exported) and the trained module."""
    from . import export as E

    p, cfg, pool_xy, patterns, out, progress, position = task
    served, record = train(Sampler(pool_xy, p, cfg, patterns), cfg, progress=progress, position=position)
    if out is None:
        return record, served
    path = out / f"{p.name}.onnx"
    E.export_onnx(served, p.d, path)
    diff = E.parity(served, path, p.d)
    if diff > 1e-5:
        raise SystemExit(f"{path}: onnxruntime and PyTorch differ by {diff:.2e} (> 1e-5)")
    record["onnx_parity_max_abs"] = diff
    record["final"] = record["history"][-1]
    (out / f"train-{p.name}.json").write_text(json.dumps(record, indent=2) + "\n")
    del record["history"]
    print(f"{p.name}: trained in {record['seconds']:.0f} s, ORT parity {diff:.1e}", file=sys.stderr)
    return record, served


def cmd_validate_paper(args) -> int:
    from . import validate as V

    return V.main_paper(args, [config_from(args, name) for name in T.default_parts()])


def cmd_validate(args) -> int:
    from . import validate as V

    return V.main_whole(args)


def cmd_fixtures(args) -> int:
    from . import fixtures as FX

    poses, _, te = load_split(args.data, args.split_seed)
    test_set = poses.subset(te)
    n = FX.write(Path(args.model), Path(args.fixtures), test_set.xy, test_set.obs,
                 M.real_patterns(test_set.obs), n=args.fixture_cases, box=test_set.box)
    print(f"wrote {n} cases to {args.fixtures}", file=sys.stderr)
    return 0


def cmd_reexport(args) -> int:
    from . import export as E

    for name, diff in E.reexport(Path(args.model)).items():
        print(f"{name}: re-exported, ORT parity {diff:.1e}", file=sys.stderr)
    return 0


def cmd_evaluate(args) -> int:
    from . import evaluate as EV

    return EV.main(args)


def cmd_compare(args) -> int:
    from . import evaluate as EV

    return EV.compare(args)


def data_options(p, split_help="seed of the 8:2 image split"):
    """--data and --split-seed (the commands, and the scripts in experiments/)."""
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="COCO person_keypoints JSON (.json or .json.gz)")
    p.add_argument("--split-seed", type=int, default=0, help=split_help)


def split_options(p):
    """--val-fraction and --val-seed: the validation persons `fit_split` holds out."""
    p.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of the training split's images held out for validation")
    p.add_argument("--val-seed", type=int, default=123, help="seed of the validation share")


def main(argv=None) -> int:
    args = parse(argv)
    return args.func(args)


def parse(argv=None) -> argparse.Namespace:
    """The command line: a command and its options."""
    ap = argparse.ArgumentParser(prog="sdrgain", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p):
        data_options(p)
        p.add_argument("--fixtures", type=Path, default=DEFAULT_FIXTURES, help="golden fixture file to write")
        p.add_argument("--fixture-cases", type=int, default=300)

    t = sub.add_parser("train", help="the default model: whole-pose network (teacher + student), calibrated "
                                     "uncertainty, ONNX + manifest + fixtures")
    common(t)
    split_options(t)
    t.add_argument("--out", type=Path, default=DEFAULT_MODEL, help="model directory to write")
    t.add_argument("--name", default="sdr-gain-coco")
    t.add_argument("--version", default="2.4.0")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.add_argument("--mirror-average", type=lambda v: v.lower() in ("1", "true", "yes"), default=False,
                   help="the exported graph also runs the mirrored pose and averages (twice the cost)")
    add_whole_options(t, "", STUDENT)
    add_whole_options(t, "teacher-", TEACHER)
    t.set_defaults(func=cmd_train)

    tp = sub.add_parser("train-paper", help="the paper's architecture: one GAIN generator per part, ONNX + "
                                            "manifest + fixtures")
    common(tp)
    tp.set_defaults(out=PAPER_MODEL, fixtures=PAPER_FIXTURES)
    tp.add_argument("--out", type=Path, default=PAPER_MODEL, help="model directory to write")
    tp.add_argument("--name", default="sdr-gain-paper")
    tp.add_argument("--version", default="1.1.0")
    tp.add_argument("--quiet", action="store_true", help="no progress bar")
    tp.add_argument("--jobs", type=int, default=0,
                    help="parts trained at once, one process each (0: as many as cores, at most one per part)")
    add_train_options(tp)
    tp.set_defaults(func=cmd_train_paper)

    v = sub.add_parser("validate", help="train a whole-pose configuration on the fit persons and score it on the "
                                        "validation persons beside the baselines (tuning without the test split)")
    data_options(v, "seed of the 8:2 image split (the test split is not used)")
    split_options(v)
    v.add_argument("--repeat", type=int, default=2, help="synthetic mask draws per validation complete person")
    v.add_argument("--baselines", action="store_true", help="also fit and score the k-NN variants")
    v.add_argument("--json", type=Path, help="write the scores here")
    v.add_argument("--quiet", action="store_true", help="no progress lines")
    v.add_argument("--mirror-average", type=lambda x: x.lower() in ("1", "true", "yes"), default=False)
    v.add_argument("--fit-share", type=share, default=1.0,
                   help="train on this share of the fit persons' images (seeded; a data-size ablation)")
    add_whole_options(v, "", STUDENT)
    add_whole_options(v, "teacher-", TEACHER)
    v.set_defaults(func=cmd_validate)

    vp = sub.add_parser("validate-paper", help="the paper architecture's tuning loop (90 %% of the training split "
                                               "fitted, the other 10 %% scored)")
    data_options(vp, "seed of the 8:2 image split (the test split is not used)")
    vp.add_argument("--val-fraction", type=float, default=0.1, help="share of the training images held out")
    vp.add_argument("--val-seed", type=int, default=123, help="seed of the held-out share")
    vp.add_argument("--repeat", type=int, default=4, help="mask draws per held-out complete person")
    vp.add_argument("--baselines", action="store_true", help="also fit and score k-NN and MissForest")
    vp.add_argument("--quick", action="store_true", help="the baselines at the evaluation's --quick sizes (for tests)")
    vp.add_argument("--json", type=Path, help="write the scores here")
    vp.add_argument("--quiet", action="store_true", help="no progress bar")
    vp.add_argument("--jobs", type=int, default=0, help="parts trained at once (0: as many as cores)")
    add_train_options(vp)
    vp.set_defaults(func=cmd_validate_paper)

    a = sub.add_parser("ablations", help="the Markdown table of a directory of `validate --json` runs")
    a.add_argument("directory", type=Path)
    a.set_defaults(func=lambda args: print(__import__("sdrgain.validate", fromlist=["x"]).ablation_table(args.directory)) or 0)

    f = sub.add_parser("fixtures", help="rewrite the golden fixtures from an exported model")
    common(f)
    f.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    f.set_defaults(func=cmd_fixtures)

    r = sub.add_parser("reexport", help="rewrite a model's ONNX files in the served form of CONTRACT.md section 5 (same weights)")
    r.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    r.set_defaults(func=cmd_reexport)

    e = sub.add_parser("evaluate", help="the paper's comparison table and ablations on our split")
    data_options(e)
    split_options(e)
    e.add_argument("--model", type=Path, default=DEFAULT_MODEL,
                   help="the model to score (the first row; default: the shipped default model)")
    e.add_argument("--paper-model", type=Path, default=PAPER_MODEL,
                   help="the paper-architecture model, scored beside it when present")
    e.add_argument("--out", type=Path, help="where evaluation.md/json go (default: the --model directory)")
    e.add_argument("--quick", action="store_true", help="small sizes (for tests)")
    e.set_defaults(func=cmd_evaluate)

    c = sub.add_parser("compare", help="two models on the test benchmarks, paired: ratio of errors with its interval")
    data_options(c)
    split_options(c)
    c.add_argument("--model", type=Path, required=True, help="the numerator (a model directory)")
    c.add_argument("--against", type=Path, default=DEFAULT_MODEL, help="the denominator (default: the shipped model)")
    c.add_argument("--json", type=Path, help="also write the results here")
    c.add_argument("--quick", action="store_true", help="small sizes (for tests)")
    c.add_argument("--on", choices=["test", "validation"], default="test",
                   help="the test split's benchmarks (a decision between finished models), or the validation "
                        "persons' (to choose a recipe without reading the test split)")
    c.set_defaults(func=cmd_compare)

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--served", action="store_true")
    if pre.parse_known_args(argv)[0].served:
        for p in (tp, vp):
            p.set_defaults(**served_defaults())
    return ap.parse_args(argv)
