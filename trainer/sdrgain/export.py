"""ONNX export of the served generators and the manifest the server reads (CONTRACT.md 5, 7)."""

from __future__ import annotations

import datetime as _dt
import json
import math
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from . import layouts
from . import transforms as T
from . import wholepose as W
from .data import sha256
from .model import MLP, ColumnScale, Folded, Served

OPSET = 17
# CONTRACT.md section 5: one input and one output per part, so that a one-pose run pays ONNX
# Runtime's fixed cost per tensor and per node as few times as it can (docs/BENCHMARKS.md,
# "One input, one output").
INPUT = "features"  # [N, 2d (+ 5)]: values·mask, mask and, for a model that reads it, the box row
OUTPUT = "estimate"  # [N, d (+ L·n)]: the point estimate, then the log radius per level
SCHEMA_VERSION = 3


def pack(values: np.ndarray, mask: np.ndarray, box: np.ndarray | None = None) -> np.ndarray:
    """A part's `features` rows (CONTRACT.md section 5): [values·mask, mask (, box)]."""
    cols = [values * mask, mask] + ([box] if box is not None else [])
    return np.concatenate(cols, axis=1).astype(np.float32)


def takes_box(entry: dict) -> bool:
    """Whether a manifest part's model reads the box row: its `features` width is 2d + 5 (in a
    manifest of schema 2, which `reexport` reads, a third input named `box`)."""
    d = 2 * len(entry["indices"])
    return any(i["name"] == "box" or i["shape"][1] == 2 * d + T.BOX_WIDTH for i in entry["inputs"])


def _export(module: torch.nn.Module, width: int, path: Path) -> None:
    """`module` (features -> estimate) as one self-contained ONNX file, dynamic batch axis."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module.eval(), (torch.rand(4, width),), str(path), input_names=[INPUT], output_names=[OUTPUT],
            dynamic_axes={n: {0: "N"} for n in (INPUT, OUTPUT)}, opset_version=OPSET, dynamo=False,
        )
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer):
        raise RuntimeError(f"{path}: has external data; the server needs a single file")


def export_onnx(served: Served, d: int, path: Path) -> None:
    """A paper-architecture generator in its folded form (the same function, fewer graph nodes;
    `parity` checks it against `served` itself): features [N, 2d] -> estimate [N, d]."""
    _export(Folded(served.eval()), 2 * d, path)


def export_whole(module, d: int, path: Path) -> None:
    """A whole-pose model (wholepose.Exported): features [N, 2d (+ 5 with the box)] -> estimate
    [N, d + L·n], the point estimate then the log radii."""
    _export(W.Packed(module), 2 * d + (T.BOX_WIDTH if module.takes_box else 0), path)


def parity_whole(module, path: Path, d: int, n: int = 2048, seed: int = 0) -> float:
    """Largest |onnxruntime - PyTorch| over the point estimate and the radii, random inputs
    (<= 1e-5 expected)."""
    rng = np.random.default_rng(seed)
    values = rng.random((n, d)).astype(np.float32)
    mask = (rng.random((n, d)) > 0.3).astype(np.float32)
    half = d // 2
    mask[:, half:] = mask[:, :half]  # x and y of a keypoint together, as the pipeline sends them
    box = None
    args = [torch.from_numpy(values), torch.from_numpy(mask)]
    if module.takes_box:
        box = rng.random((n, T.BOX_WIDTH)).astype(np.float32)
        box[:, 4] = 1.0
        box[::3] = 0.0  # no box
        args.append(torch.from_numpy(box))
    with torch.no_grad():
        want = [t.numpy() for t in module(*args)]
    got = ort_runner(path)(values, mask, box)
    return float(max(np.abs(g - w).max() for g, w in zip(got, want)))


_EXP = np.frompyfunc(math.exp, 1, 1)


def radii(log_radius: np.ndarray) -> np.ndarray:
    """The radii of the graph's log radii (CONTRACT.md section 5), float64: the C library's
    exp of each float32 value, which is what the server takes (Rust's f64::exp), so that the
    trainer's pixels and the server's agree to the bit."""
    return _EXP(np.asarray(log_radius, np.float64)).astype(np.float64)


def session(path: Path) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def ort_runner(path: Path):
    """pipeline runner over an ONNX file (CONTRACT.md section 5): the imputed values, or
    (imputed, radius) when the graph has radius columns (`estimate` wider than d; the radius
    is exp of its log, as the server takes it). d and the box input follow from the widths:
    `features` is 2d, or 2d + 5 (odd) with the box."""
    sess = session(path)
    width = sess.get_inputs()[0].shape[1]
    box_input = width % 2 == 1
    d = (width - (T.BOX_WIDTH if box_input else 0)) // 2
    radius_width = sess.get_outputs()[0].shape[1] - d

    def estimate(values: np.ndarray, mask: np.ndarray, box: np.ndarray | None = None) -> np.ndarray:
        if box_input and box is None:
            box = np.zeros((len(values), T.BOX_WIDTH), np.float32)
        return sess.run([OUTPUT], {INPUT: pack(values, mask, box if box_input else None)})[0]

    if radius_width > 0:
        def run_both(values: np.ndarray, mask: np.ndarray, box: np.ndarray | None = None):
            out = estimate(values, mask, box)
            return out[:, :d], radii(out[:, d:])

        run_both.takes_box = box_input
        return run_both

    def run(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return estimate(values, mask)

    return run


def parity(module: Served | Folded, path: Path, d: int, n: int = 2048, seed: int = 0) -> float:
    """Largest |onnxruntime - PyTorch| over random inputs of a paper-architecture generator
    (`Served`, or its `Folded` form, which reads the packed features); the caller checks it
    against 1e-5."""
    rng = np.random.default_rng(seed)
    values = rng.random((n, d)).astype(np.float32)
    mask = (rng.random((n, d)) > 0.3).astype(np.float32)
    with torch.no_grad():
        if isinstance(module, Folded):
            want = module(torch.from_numpy(pack(values, mask))).numpy()
        else:
            want = module(torch.from_numpy(values), torch.from_numpy(mask)).numpy()
    got = ort_runner(path)(values, mask)
    return float(np.abs(got - want).max())


def folded_from_onnx(path: Path, entry: dict, fill: float) -> Folded:
    """Rebuilds a paper-architecture generator's `Folded` form from its ONNX file, for
    `reexport`: from the initializers of an unfolded export (named by `Served`'s state dict:
    files written before exports were folded), or of a folded one (named by `Folded`'s)."""
    model = onnx.load(str(path))
    state = {i.name: torch.from_numpy(onnx.numpy_helper.to_array(i).copy()) for i in model.graph.initializer}
    net, cs = entry["network"], entry["column_scale"]
    if any(k.startswith("generator.") for k in state):
        served = Served(MLP(len(cs["lo"]), net["hidden"], net["layers"], net["residual"]),
                        ColumnScale(cs["lo"], cs["hi"]), fill)
        served.load_state_dict(state)
        return Folded(served.eval()).eval()
    if "first.weight" not in state:
        raise ValueError(f"{path}: neither an unfolded nor a folded export (no generator.* or first.* initializers)")
    return Folded.from_state(state, net["residual"]).eval()


def whole_from_dir(model_dir: Path, entry: dict):
    """The exported module (wholepose.Exported) of a whole-pose model directory, rebuilt from
    its pose.onnx weights (either graph form) and the manifest's radius factors."""
    net = entry["network"]
    if net.get("mirror_average"):
        raise ValueError(f"{model_dir}: a mirror-averaged graph is not rebuilt from its weights")
    pose = W.PoseNet(net["hidden"], net["layers"], net["residual"], box=takes_box(entry))
    W.load_initial(pose, W.onnx_state(model_dir), str(model_dir))
    return W.Exported(pose, np.asarray(entry["calibration"]["factors"])).eval()


def reexport(model_dir: Path) -> dict[str, float]:
    """Rewrites every part's ONNX file in the served form of CONTRACT.md section 5 (schema 3:
    one `features` input, one `estimate` output, folded) from the weights of its file, whichever
    earlier form it has (the paper's generators: unfolded or folded; a whole-pose model: its
    output layer and radius factors, `wholepose.Exported`), checks onnxruntime against PyTorch
    (<= 1e-5), and updates the manifest's tensors, digests and schema version. Returns the
    parity per part."""
    path = model_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    diffs = {}
    for entry in manifest["parts"]:
        file = model_dir / entry["file"]
        tmp = file.with_suffix(".packed.onnx")
        d = 2 * len(entry["indices"])
        box = takes_box(entry)
        if entry["network"].get("architecture") == "whole-pose mlp":
            module = whole_from_dir(model_dir, entry)
            export_whole(module, d, tmp)
            diff = parity_whole(module, tmp, d)
        else:
            folded = folded_from_onnx(file, entry, manifest["normalization"]["fill"])
            _export(folded, 2 * d, tmp)
            diff = parity(folded, tmp, d)
        if diff > 1e-5:
            tmp.unlink()
            raise RuntimeError(f"{file}: re-exported graph differs by {diff:.2e} (> 1e-5)")
        tmp.replace(file)
        entry.update(tensor_spec(d, len(entry.get("radius_levels", [])), box))
        entry["sha256"] = sha256(file)
        diffs[entry["name"]] = diff
    manifest["schema_version"] = SCHEMA_VERSION
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return diffs


def tensor_spec(d: int, radius_levels: int = 0, box: bool = False) -> dict:
    """A part's declared tensors (CONTRACT.md section 5): `features` and `estimate`."""
    spec = lambda name, w: {"name": name, "dtype": "float32", "shape": [None, w]}  # noqa: E731
    return {"inputs": [spec(INPUT, 2 * d + (T.BOX_WIDTH if box else 0))],
            "outputs": [spec(OUTPUT, d + radius_levels * (d // 2))]}


def part_entry(p: T.PartParams, file: Path, network: dict, extra: dict | None = None,
               radius_levels: tuple[float, ...] = (), box: bool = False) -> dict:
    """A manifest part (CONTRACT.md section 7): the contract constants, the file and its
    tensors; `radius_levels` when the graph's `estimate` has radius columns."""
    entry = {
        "name": p.name,
        "indices": list(p.indices),
        "anchors": [p.indices[p.anchors[0]], p.indices[p.anchors[1]]],
        "rotate": p.rotate,
        "span": p.span,
        "min_observed": p.min_observed,
        "min_extent_px": p.min_extent_px,
        "file": file.name,
        "sha256": sha256(file),
        **tensor_spec(p.d, len(radius_levels), box),
        "network": network,
    }
    if radius_levels:
        entry["radius_levels"] = list(radius_levels)
    entry.update(extra or {})
    return entry


def gain_part_entry(p: T.PartParams, file: Path, train_record: dict) -> dict:
    """A separated (paper-architecture) generator's part entry."""
    cfg = train_record["config"]
    return part_entry(p, file, {"architecture": "gain", "hidden": cfg["hidden"], "layers": cfg["layers"],
                                "residual": cfg["residual"]}, {"column_scale": train_record["column_scale"]})


def write_manifest(out_dir: Path, name: str, version: str, parts: dict[str, T.PartParams],
                   records: dict[str, dict], data_info: dict, fill: float,
                   evaluation: dict | None = None) -> dict:
    """The manifest of a separated (paper-architecture) model."""
    entries = [gain_part_entry(p, out_dir / f"{p.name}.onnx", records[p.name]) for p in parts.values()]
    training = {n: {k: v for k, v in r.items() if k != "column_scale"} for n, r in records.items()}
    return write_manifest_entries(out_dir, name, version, entries, training, data_info,
                                  {"mode": "observed", "fill": fill}, evaluation)


def write_manifest_entries(out_dir: Path, name: str, version: str, entries: list[dict], training: dict,
                           data_info: dict, normalization: dict, evaluation: dict | None = None) -> dict:
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "model": {"name": name, "version": version,
                  "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()},
        "layout": "openpose18",
        "keypoints": list(layouts.OPENPOSE18),
        "normalization": normalization,
        "parts": entries,
        "training": training,
        "data": data_info,
        "evaluation": evaluation or {},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_parts(manifest: dict) -> dict[str, T.PartParams]:
    """PartParams from a manifest (the inverse of part_entry's contract fields)."""
    out = {}
    for e in manifest["parts"]:
        idx = tuple(e["indices"])
        out[e["name"]] = T.PartParams(e["name"], idx, (idx.index(e["anchors"][0]), idx.index(e["anchors"][1])),
                                      float(e["span"]), int(e["min_observed"]), float(e["min_extent_px"]),
                                      rotate=bool(e.get("rotate", True)))
    return out


def record_evaluation(model_dir: Path, summary: dict) -> None:
    """Writes the evaluation headline into the manifest (its ONNX digests are untouched)."""
    path = model_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["evaluation"] = summary
    path.write_text(json.dumps(manifest, indent=2) + "\n")
