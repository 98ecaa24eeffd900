"""The graphs benches/ort.rs times (issue 13: where a one-pose run's time goes), and how much
accuracy the int8 one costs. Runs with the trainer's environment (.venv: onnx, onnxruntime,
the trainer's package); scripts/bench-ort calls both commands.

    .venv/bin/python scripts/ort_variants.py write DIR      # DIR/*.onnx
    .venv/bin/python scripts/ort_variants.py accuracy DIR   # int8 against float32, validation persons

`write` puts in DIR: the shipped files (head.onnx, body.onnx, pose.onnx, copied), floor.onnx
(one Mul node: the cost of any run), pose-apart.onnx (the default model's graph in the form of
manifest schema 2, which the server read until 2026-12-24: inputs values, mask and box apart,
multiplied and concatenated in the graph, outputs imputed and radius from two output layers and
an exp; the same weights, checked to compute the same), paper-one-graph.onnx (the paper
model's head and body as one graph, tensors prefixed `head.` / `body.`, each part its own batch
axis), pose-int8.onnx (the
default model's weights quantized to int8 per output channel, activations quantized at run time:
onnxruntime.quantization.quantize_dynamic) with its manifest.json (the shipped one, digest
updated), so that the trainer can score it as a model directory.

`accuracy` scores pose-int8 against the shipped pose.onnx on the *validation* persons (the
training split's held-out share; the test split is not read), paired, with the bootstrap
interval over images: the same benchmarks and scoring as `python -m sdrgain compare`. It also
says whether a pose's answer depends on the other poses of its batch (the server batches
callers' poses together): run alone and among 63 others, for both graphs.
"""

import hashlib
import json
import shutil
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "models" / "sdr-gain-paper"
DEFAULT = ROOT / "models" / "sdr-gain-coco"


def write(out: Path) -> None:
    import onnx
    from onnx import TensorProto, compose, helper
    from onnxruntime.quantization import QuantType, quantize_dynamic

    out.mkdir(parents=True, exist_ok=True)
    for f in (PAPER / "head.onnx", PAPER / "body.onnx", DEFAULT / "pose.onnx"):
        shutil.copyfile(f, out / f.name)

    def tensor(name, width):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", width])

    graph = helper.make_graph(
        [helper.make_node("Mul", ["values", "mask"], ["imputed"])],
        "floor",
        [tensor("values", 10), tensor("mask", 10)],
        [tensor("imputed", 10)],
    )
    floor = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    floor.ir_version = 8
    onnx.checker.check_model(floor)
    onnx.save(floor, out / "floor.onnx")

    onnx.save(apart(onnx.load(DEFAULT / "pose.onnx")), out / "pose-apart.onnx")
    check_apart(out)

    parts = []
    for name in ("head", "body"):
        m = compose.add_prefix(onnx.load(PAPER / f"{name}.onnx"), f"{name}.")
        # each part its own batch axis: a call may give one part rows and the other none
        for v in list(m.graph.input) + list(m.graph.output):
            v.type.tensor_type.shape.dim[0].dim_param = f"{name}.N"
        parts.append(m)
    merged = compose.merge_models(parts[0], parts[1], io_map=[])
    onnx.checker.check_model(merged)
    onnx.save(merged, out / "paper-one-graph.onnx")
    check_one_graph(out)

    int8 = out / "int8"
    int8.mkdir(exist_ok=True)
    quantize_dynamic(str(DEFAULT / "pose.onnx"), str(int8 / "pose.onnx"), weight_type=QuantType.QInt8, per_channel=True)
    shutil.copyfile(int8 / "pose.onnx", out / "pose-int8.onnx")
    manifest = json.loads((DEFAULT / "manifest.json").read_text())
    manifest["parts"][0]["sha256"] = hashlib.sha256((int8 / "pose.onnx").read_bytes()).hexdigest()
    (int8 / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"wrote {', '.join(sorted(p.name for p in out.glob('*.onnx')))} and int8/ in {out}")


def apart(packed):
    """The schema-2 form of a packed whole-pose graph (CONTRACT.md section 5): the same nodes
    between a Mul and Concat of the three inputs and the output layer split in two, the radius
    through an Exp."""
    from onnx import TensorProto, helper, numpy_helper

    g = packed.graph
    init = {t.name: t for t in g.initializer}
    last = g.node[-1]
    assert last.op_type == "Gemm" and last.output[0] == "estimate", last
    w = numpy_helper.to_array(init[last.input[1]])
    b = numpy_helper.to_array(init[last.input[2]])
    d = (g.input[0].type.tensor_type.shape.dim[1].dim_value - 5) // 2  # [values·mask, mask, box]
    inits = [t for t in g.initializer if t.name not in (last.input[1], last.input[2])]
    for name, arr in (("pred.w", w[:d]), ("pred.b", b[:d]), ("radius.w", w[d:]), ("radius.b", b[d:])):
        inits.append(numpy_helper.from_array(arr, name))
    h = last.input[0]
    nodes = [
        helper.make_node("Mul", ["values", "mask"], ["masked"]),
        helper.make_node("Concat", ["masked", "mask", "box"], ["features"], axis=1),
        *g.node[:-1],
        helper.make_node("Gemm", [h, "pred.w", "pred.b"], ["imputed"], transB=1),
        helper.make_node("Gemm", [h, "radius.w", "radius.b"], ["log_radius"], transB=1),
        helper.make_node("Exp", ["log_radius"], ["radius"]),
    ]

    def tensor(name, width):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", width])

    graph = helper.make_graph(
        nodes,
        "apart",
        [tensor("values", d), tensor("mask", d), tensor("box", 5)],
        [tensor("imputed", d), tensor("radius", w.shape[0] - d)],
        inits,
    )
    model = helper.make_model(graph, opset_imports=list(packed.opset_import))
    model.ir_version = packed.ir_version
    return model


def check_apart(out: Path) -> None:
    """pose-apart.onnx computes what pose.onnx computes."""
    import numpy as np
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    values = rng.random((8, 36), dtype=np.float32)
    mask = (rng.random((8, 36)) < 0.6).astype(np.float32)
    box = np.zeros((8, 5), np.float32)
    box[::2] = [0.1, 0.2, 0.8, 0.9, 1.0]
    packed = ort.InferenceSession(str(out / "pose.onnx"), providers=["CPUExecutionProvider"])
    est = packed.run(None, {"features": np.concatenate([values * mask, mask, box], 1)})[0]
    sess = ort.InferenceSession(str(out / "pose-apart.onnx"), providers=["CPUExecutionProvider"])
    imputed, radius = sess.run(None, {"values": values, "mask": mask, "box": box})
    if not (np.allclose(imputed, est[:, :36], atol=1e-6) and np.allclose(radius, np.exp(est[:, 36:]), rtol=1e-5)):
        sys.exit("pose-apart.onnx differs from pose.onnx")


def check_one_graph(out: Path) -> None:
    """The merged graph computes what the two files compute (else the timing compares unlike
    work)."""
    import numpy as np
    import onnxruntime as ort

    def session(path):
        return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    rng = np.random.default_rng(0)
    feeds, expected = {}, {}
    for name, width in (("head", 10), ("body", 26)):
        values = rng.random((4, width), dtype=np.float32)
        mask = (rng.random((4, width)) < 0.6).astype(np.float32)
        features = np.concatenate([values * mask, mask], 1)
        feeds[f"{name}.features"] = features
        expected[name] = session(out / f"{name}.onnx").run(["estimate"], {"features": features})[0]
    got = session(out / "paper-one-graph.onnx").run(["head.estimate", "body.estimate"], feeds)
    for (name, want), have in zip(expected.items(), got, strict=True):
        if not np.allclose(want, have, atol=1e-6):
            sys.exit(f"paper-one-graph.onnx: part {name} differs from {name}.onnx")


def batch_dependence(out: Path) -> None:
    """Largest change of one pose's answer between running it alone and in a batch of 64 (the
    others spanning a wider range), per graph. quantize_dynamic quantizes each layer's input
    with one scale for the whole tensor, i.e. for the whole batch."""
    import numpy as np
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    values = rng.random((64, 36), dtype=np.float32)
    values[1:] *= 3.0
    mask = (rng.random((64, 36)) < 0.7).astype(np.float32)
    features = np.concatenate([values * mask, mask, np.zeros((64, 5), np.float32)], 1)
    for name, path in (("float32", DEFAULT / "pose.onnx"), ("int8", out / "int8" / "pose.onnx")):
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        alone = sess.run(["estimate"], {"features": features[:1]})[0][0, :36]
        batched = sess.run(["estimate"], {"features": features})[0][0, :36]
        print(
            f"{name}: one pose alone against in a batch of 64, largest difference "
            f"{float(np.abs(alone - batched).max()):.2e} (normalized units)"
        )


def accuracy(out: Path) -> None:
    batch_dependence(out)
    sys.path.insert(0, str(ROOT / "trainer"))
    from sdrgain import benchmarks as BM
    from sdrgain import cli
    from sdrgain import evaluate as EV

    args = types.SimpleNamespace(data=cli.DEFAULT_DATA, split_seed=0, val_fraction=0.1, val_seed=123)
    _, _, _, _, val = cli.fit_split(args)
    benches = BM.build(val, seed=EV.FULL.seed + 1)
    a, b = EV.model_method("int8", out / "int8"), EV.model_method("float32", DEFAULT)
    rows = EV.paired(a, b, benches, EV.FULL)
    print("pose.onnx with int8 weights against the shipped float32 pose.onnx, validation persons\n")
    print("| benchmark | keypoints | int8 | float32 | ratio [95 % interval] |\n|---|---:|---:|---:|---|")
    for kind, r in rows.items():
        print(
            f"| {BM.LABEL[kind]} | {r['n']} | {r['model']:.4f} | {r['against']:.4f} | "
            f"{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] |"
        )
    (out / "int8-accuracy.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("write", "accuracy"):
        sys.exit(__doc__)
    {"write": write, "accuracy": accuracy}[sys.argv[1]](Path(sys.argv[2]))
