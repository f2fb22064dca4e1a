"""ONNX export (opset 17, batch 1, K = 20) with the action space in the metadata, and the checks
the model card reports: ONNX Runtime vs PyTorch parity, permutation equivariance.

    python -m robohitch_training.export --checkpoint C.pt --out M.onnx [--data DIR|X.npz]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import torch

from .model import ExportWrapper, ModelConfig, RoboHitchPolicy, N_K

INPUTS = ["rgb", "keypoints", "keypoint_uv"]
OUTPUTS = ["pick_logits", "rotation_logits", "place_logits", "done_logit"]
OPSET = 17
META_FORMAT = "robohitch-policy"
META_VERSION = 1


def load_checkpoint(path: Path) -> RoboHitchPolicy:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        m = RoboHitchPolicy(ModelConfig.from_json(ck["model_config"]))
        m.load_state_dict(ck["state_dict"])
    except (OSError, KeyError, RuntimeError, ValueError, TypeError) as e:
        raise SystemExit(f"{path}: not a robohitch policy checkpoint: {e}")
    m.eval()
    return m


def metadata(c: ModelConfig, extra: dict | None = None) -> dict[str, str]:
    w, h = c.place_cells
    meta = {
        "format": META_FORMAT,
        "version": str(META_VERSION),
        "variant": c.variant,
        "rotation_bins": str(c.rotation_bins),
        "place_cells_w": str(w),
        "place_cells_h": str(h),
        "place_cell_px": repr(float(c.place_cell_px)),
        "place_origin_u_px": repr(float(c.place_origin_px[0])),
        "place_origin_v_px": repr(float(c.place_origin_px[1])),
        "image_scale": str(c.image_scale),
        "keypoints": str(N_K),
        "model_config": json.dumps(c.to_json()),
    }
    for k, v in (extra or {}).items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    return meta


def example_inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (1, 480, 640, 3), dtype=torch.uint8, generator=g)
    kp = torch.tensor([0.75, 0.25, 0.006]) + 0.1 * torch.randn(1, N_K, 3, generator=g) * torch.tensor([1.0, 1.0, 0.02])
    uv = torch.tensor([320.0, 240.0]) + 150.0 * torch.randn(1, N_K, 2, generator=g)
    return rgb, kp.float(), uv.float()


def export(model: RoboHitchPolicy, path: Path, extra_meta: dict | None = None) -> Path:
    model.eval()
    wrapper = ExportWrapper(model).eval()
    args = example_inputs()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.onnx")
    with torch.no_grad():
        torch.onnx.export(wrapper, args, str(tmp), input_names=INPUTS, output_names=OUTPUTS, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    m = onnx.load(str(tmp))
    # The interface is static (batch 1): state every output's shape exactly, whatever the tracer
    # left symbolic.
    w, h = model.c.place_cells
    shapes = {"pick_logits": [1, N_K], "rotation_logits": [1, model.c.rotation_bins], "place_logits": [1, h, w], "done_logit": [1]}
    for o in m.graph.output:
        dims = o.type.tensor_type.shape.dim
        for d, n in zip(dims, shapes[o.name]):
            d.ClearField("dim_param")
            d.dim_value = n
    onnx.checker.check_model(m)
    for k, v in metadata(model.c, extra_meta).items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(tmp))
    tmp.rename(path)
    return path


def session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run_onnx(sess, rgb: np.ndarray, kp: np.ndarray, uv: np.ndarray):
    return sess.run(OUTPUTS, {"rgb": rgb, "keypoints": kp, "keypoint_uv": uv})


@torch.no_grad()
def run_torch(model: RoboHitchPolicy, rgb: np.ndarray, kp: np.ndarray, uv: np.ndarray):
    out = ExportWrapper(model).eval()(torch.from_numpy(rgb), torch.from_numpy(kp), torch.from_numpy(uv))
    return [o.numpy() for o in out]


def samples_from(data, n: int, seed: int = 0):
    """n (rgb, keypoints, keypoint_uv) observations at full resolution: from demonstration
    directories when given (their step files), else random."""
    out = []
    if data is not None:
        from . import data as D

        paths = sorted(p for d in data for p in Path(d).rglob("step_*.npz"))
        rng = np.random.default_rng(seed)
        for p in rng.permutation(paths):
            z = np.load(p)
            if z["keypoints"].shape != (N_K, 3):
                continue
            out.append((z["rgb"][None], z["keypoints"][None].astype(np.float32), z["keypoint_pixels"][None].astype(np.float32)))
            if len(out) == n:
                break
    for i in range(len(out), n):
        out.append(tuple(t.numpy() for t in example_inputs(seed + 1 + i)))
    return out


def parity(model: RoboHitchPolicy, onnx_path: Path, samples) -> dict:
    """ONNX Runtime vs PyTorch on the same inputs: largest logit difference, arg-max agreement."""
    sess = session(onnx_path)
    worst = {k: 0.0 for k in OUTPUTS}
    same_argmax = 0
    for rgb, kp, uv in samples:
        a = run_onnx(sess, rgb, kp, uv)
        b = run_torch(model, rgb, kp, uv)
        for k, x, y in zip(OUTPUTS, a, b):
            worst[k] = max(worst[k], float(np.abs(x - y).max()))
        same_argmax += int(all(int(np.argmax(x)) == int(np.argmax(y)) for x, y in zip(a[:3], b[:3])) and ((a[3] > 0) == (b[3] > 0)).all())
    return {"samples": len(samples), "max_abs_diff": worst, "argmax_identical": same_argmax}


def permutation_check(run, samples, seed: int = 0) -> float:
    """Shuffling keypoints with their pixels permutes pick_logits the same way and leaves the
    other outputs unchanged: the largest deviation over the samples."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    for rgb, kp, uv in samples:
        perm = rng.permutation(N_K)
        a = run(rgb, kp, uv)
        b = run(rgb, kp[:, perm], uv[:, perm])
        worst = max(worst, float(np.abs(a[0][:, perm] - b[0]).max()))
        for x, y in zip(a[1:], b[1:]):
            worst = max(worst, float(np.abs(x - y).max()))
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tiny", type=Path, metavar="CONFIG", help="write the tiny random-weight interface model (its directory is --out)")
    ap.add_argument("--bad-models", type=Path, metavar="CONFIG", help="write models the runtime must refuse (into the directory --out)")
    ap.add_argument("--data", type=Path, nargs="*", help="demonstration directories for the parity samples")
    ap.add_argument("--samples", type=int, default=50)
    args = ap.parse_args(argv)
    if args.tiny:
        print(json.dumps(write_tiny(args.out, args.tiny)))
        return 0
    if args.bad_models:
        print(json.dumps(write_bad_models(args.out, args.bad_models)))
        return 0
    if args.checkpoint is None:
        ap.error("--checkpoint is required")
    model = load_checkpoint(args.checkpoint)
    export(model, args.out)
    smp = samples_from(args.data, args.samples)
    par = parity(model, args.out, smp)
    sess = session(args.out)
    perm = permutation_check(lambda r, k, u: run_onnx(sess, r, k, u), smp[:10])
    print(json.dumps({"onnx": str(args.out), "parity": par, "permutation_max_dev_onnx": perm}))
    return 0



def write_tiny(out: Path, config: Path, seed: int = 0) -> dict:
    """The tiny random-weight model for the Rust side's tests: `robohitch_tiny.onnx`, its
    checkpoint, and `reference.npz` (inputs and the outputs ONNX Runtime computes for them)."""
    from .train import Experiment

    exp = Experiment.load(config)
    torch.manual_seed(seed)
    model = RoboHitchPolicy(exp.model).eval()
    with torch.no_grad():
        # Random weights, but a done classifier that stays quiet (p ≈ 0.02), so the process
        # tests see actions rather than an episode that ends at once.
        model.done_head[-1].bias.fill_(-4.0)
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"model_config": exp.model.to_json(), "state_dict": model.state_dict(), "experiment": "tiny (random weights)"}, out / "robohitch_tiny.pt")
    p = export(model, out / "robohitch_tiny.onnx", {"weights": "random (seed %d): an interface fixture, not a policy" % seed})
    _, kp, uv = (t.numpy() for t in example_inputs(seed))
    i, j = np.mgrid[0:480, 0:640]
    rgb = np.stack([(i * 3 + j) % 256, (j * 2) % 256, (i + 2 * j) % 256], -1).astype(np.uint8)[None]
    outs = run_onnx(session(p), rgb, kp, uv)
    np.savez_compressed(out / "reference.npz", rgb=rgb, keypoints=kp, keypoint_uv=uv, **dict(zip(OUTPUTS, outs)))
    return {"onnx": str(p), "outputs": {k: list(v.shape) for k, v in zip(OUTPUTS, outs)}}


def write_bad_models(out: Path, config: Path) -> list[str]:
    """Models the runtime must refuse, for its tests: other input names, another N_r, NaN
    outputs, another metadata format."""
    from .train import Experiment

    exp = Experiment.load(config)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    written = []
    m = RoboHitchPolicy(exp.model).eval()
    w = ExportWrapper(m).eval()
    with torch.no_grad():
        torch.onnx.export(w, example_inputs(), str(out / "wrong_names.onnx"), input_names=["image", "keypoints", "keypoint_uv"], output_names=OUTPUTS, opset_version=OPSET, dynamo=False)
    written.append("wrong_names.onnx")
    c9 = ModelConfig.from_json({**exp.model.to_json(), "rotation_bins": 9})
    export(RoboHitchPolicy(c9), out / "wrong_nr.onnx")
    written.append("wrong_nr.onnx")
    nan = RoboHitchPolicy(exp.model).eval()
    with torch.no_grad():
        nan.pick_head[-1].bias.fill_(float("nan"))
    export(nan, out / "nan.onnx")
    written.append("nan.onnx")
    p = export(RoboHitchPolicy(exp.model), out / "wrong_format.onnx")
    mo = onnx.load(str(p))
    for prop in mo.metadata_props:
        if prop.key == "format":
            prop.value = "something-else"
    onnx.save(mo, str(p))
    written.append("wrong_format.onnx")
    return written


if __name__ == "__main__":
    sys.exit(main())
