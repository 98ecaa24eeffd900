"""ONNX export of the served generators and the manifest the server reads (CONTRACT.md 5, 7)."""

from __future__ import annotations

import datetime as _dt
import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from . import layouts
from . import transforms as T
from .data import sha256
from .model import MLP, ColumnScale, Folded, Served

OPSET = 17
INPUTS = ("values", "mask")
BOX = "box"  # optional third input: the person box row (CONTRACT.md section 5, transforms.box_rows)
OUTPUT = "imputed"
RADIUS = "radius"  # optional second output: uncertainty radii per level (CONTRACT.md section 5)
SCHEMA_VERSION = 2


def export_onnx(served: Served, d: int, path: Path) -> None:
    """One self-contained file with a dynamic batch axis, of `served` in its folded form (the
    same function, fewer graph nodes; `parity` checks it against `served` itself)."""
    served = Folded(served.eval()).eval()
    example = (torch.rand(4, d), (torch.rand(4, d) > 0.3).float())
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            served, example, str(path), input_names=list(INPUTS), output_names=[OUTPUT],
            dynamic_axes={n: {0: "N"} for n in (*INPUTS, OUTPUT)}, opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer):
        raise RuntimeError(f"{path}: has external data; the server needs a single file")


def export_whole(module, d: int, path: Path) -> None:
    """A whole-pose model (wholepose.Exported): outputs imputed [N, d] and radius [N, L·n];
    inputs values and mask, and box when the module takes one."""
    example = (torch.rand(4, d), (torch.rand(4, d) > 0.3).float())
    inputs = list(INPUTS)
    if module.takes_box:
        example += (torch.rand(4, T.BOX_WIDTH),)
        inputs.append(BOX)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(), example, str(path), input_names=inputs, output_names=[OUTPUT, RADIUS],
            dynamic_axes={n: {0: "N"} for n in (*inputs, OUTPUT, RADIUS)}, opset_version=OPSET, dynamo=False,
        )
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer):
        raise RuntimeError(f"{path}: has external data; the server needs a single file")


def parity_whole(module, path: Path, d: int, n: int = 2048, seed: int = 0) -> float:
    """Largest |onnxruntime - PyTorch| over both outputs, random inputs (<= 1e-5 expected)."""
    rng = np.random.default_rng(seed)
    values = rng.random((n, d)).astype(np.float32)
    mask = (rng.random((n, d)) > 0.3).astype(np.float32)
    half = d // 2
    mask[:, half:] = mask[:, :half]  # x and y of a keypoint together, as the pipeline sends them
    feed = {"values": values, "mask": mask}
    args = [torch.from_numpy(values), torch.from_numpy(mask)]
    if module.takes_box:
        box = rng.random((n, T.BOX_WIDTH)).astype(np.float32)
        box[:, 4] = 1.0
        box[::3] = 0.0  # no box
        feed[BOX] = box
        args.append(torch.from_numpy(box))
    with torch.no_grad():
        want = [t.numpy() for t in module(*args)]
    got = session(path).run([OUTPUT, RADIUS], feed)
    return float(max(np.abs(g - w).max() for g, w in zip(got, want)))


def session(path: Path) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def ort_runner(path: Path):
    """pipeline runner over an ONNX file: the imputed output, or (imputed, radius) when the
    graph has the radius output."""
    sess = session(path)
    names = [o.name for o in sess.get_outputs()]
    takes_box = BOX in [i.name for i in sess.get_inputs()]
    if RADIUS in names:
        def run_both(values: np.ndarray, mask: np.ndarray, box: np.ndarray | None = None):
            feed = {"values": values, "mask": mask}
            if takes_box:
                feed[BOX] = np.zeros((len(values), T.BOX_WIDTH), np.float32) if box is None else box
            imputed, radius = sess.run([OUTPUT, RADIUS], feed)
            return imputed, radius

        run_both.takes_box = takes_box
        return run_both

    def run(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return sess.run([OUTPUT], {"values": values, "mask": mask})[0]

    return run


def parity(served: Served, path: Path, d: int, n: int = 2048, seed: int = 0) -> float:
    """Largest |onnxruntime - PyTorch| over random inputs; the caller checks it against 1e-5."""
    rng = np.random.default_rng(seed)
    values = rng.random((n, d)).astype(np.float32)
    mask = (rng.random((n, d)) > 0.3).astype(np.float32)
    with torch.no_grad():
        want = served(torch.from_numpy(values), torch.from_numpy(mask)).numpy()
    got = ort_runner(path)(values, mask)
    return float(np.abs(got - want).max())


def served_from_onnx(path: Path, entry: dict, fill: float) -> Served:
    """Rebuilds `Served` from an unfolded export (initializers named by its state dict: files
    written before exports were folded), for `reexport`."""
    model = onnx.load(str(path))
    state = {i.name: torch.from_numpy(onnx.numpy_helper.to_array(i).copy()) for i in model.graph.initializer}
    if not any(k.startswith("generator.") for k in state):
        raise ValueError(f"{path}: not an unfolded export (no generator.* initializers)")
    net, cs = entry["network"], entry["column_scale"]
    served = Served(MLP(len(cs["lo"]), net["hidden"], net["layers"], net["residual"]),
                    ColumnScale(cs["lo"], cs["hi"]), fill)
    served.load_state_dict(state)
    return served.eval()


def whole_from_dir(model_dir: Path, entry: dict):
    """The exported module (wholepose.Exported) of a whole-pose model directory, rebuilt from
    its pose.onnx weights (either graph form) and the manifest's radius factors."""
    from . import wholepose as W

    net = entry["network"]
    if net.get("mirror_average"):
        raise ValueError(f"{model_dir}: a mirror-averaged graph is not rebuilt from its weights")
    pose = W.PoseNet(net["hidden"], net["layers"], net["residual"], box=any(i["name"] == BOX for i in entry["inputs"]))
    W.load_initial(pose, W.onnx_state(model_dir), str(model_dir))
    return W.Exported(pose, np.asarray(entry["calibration"]["factors"])).eval()


def reexport(model_dir: Path) -> dict[str, float]:
    """Rewrites every part's ONNX file in the folded form from the weights of its file (the
    paper's generators: column scale and fill into the first layer, from an unfolded file; a
    whole-pose model: its output layer and radius factors, `wholepose.Exported`), checks
    onnxruntime against PyTorch (<= 1e-5) and updates the manifest's digests. Returns the
    parity per part."""
    path = model_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    diffs = {}
    for entry in manifest["parts"]:
        file = model_dir / entry["file"]
        tmp = file.with_suffix(".folded.onnx")
        if entry["network"].get("architecture") == "whole-pose mlp":
            module, d = whole_from_dir(model_dir, entry), 2 * len(entry["indices"])
            export_whole(module, d, tmp)
            diff = parity_whole(module, tmp, d)
        else:
            served = served_from_onnx(file, entry, manifest["normalization"]["fill"])
            d = len(entry["column_scale"]["lo"])
            export_onnx(served, d, tmp)
            diff = parity(served, tmp, d)
        if diff > 1e-5:
            tmp.unlink()
            raise RuntimeError(f"{file}: folded export differs by {diff:.2e} (> 1e-5)")
        tmp.replace(file)
        entry["sha256"] = sha256(file)
        diffs[entry["name"]] = diff
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return diffs


def tensor_spec(d: int, radius_levels: int = 0, box: bool = False) -> dict:
    spec = lambda name, w: {"name": name, "dtype": "float32", "shape": [None, w]}  # noqa: E731
    outputs = [spec(OUTPUT, d)] + ([spec(RADIUS, radius_levels * (d // 2))] if radius_levels else [])
    inputs = [spec(n, d) for n in INPUTS] + ([spec(BOX, T.BOX_WIDTH)] if box else [])
    return {"inputs": inputs, "outputs": outputs}


def part_entry(p: T.PartParams, file: Path, network: dict, extra: dict | None = None,
               radius_levels: tuple[float, ...] = (), box: bool = False) -> dict:
    """A manifest part (CONTRACT.md section 7): the contract constants, the file and its
    tensors; `radius_levels` when the graph has the radius output."""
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
