"""Inference peers for bench-inference: ONNX Runtime's Python binding (the same session options
as the inference process: 1 intra-op thread, 1 inter-op, sequential, no spinning) and PyTorch
eager (1 thread) on the same model and the same observation. Prints JSON: peer -> list of ns.

    python bench/python/inference_peers.py --model M.onnx --checkpoint M.pt --observation step.npz --reps N
"""
import argparse
import json
import os
import sys
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--checkpoint")
    ap.add_argument("--observation", required=True)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--cpu", type=int, default=1, help="the CPU ours runs on")
    a = ap.parse_args()
    try:
        os.sched_setaffinity(0, {a.cpu})
    except OSError:
        pass
    z = np.load(a.observation)
    feed = {"rgb": z["rgb"][None], "keypoints": z["keypoints"][None].astype(np.float32), "keypoint_uv": z["keypoint_pixels"][None].astype(np.float32)}
    out = {}
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    s = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    for _ in range(a.warmup):
        s.run(None, feed)
    ts = []
    for _ in range(a.reps):
        t0 = time.perf_counter_ns()
        s.run(None, feed)
        ts.append(time.perf_counter_ns() - t0)
    out["onnxruntime-python"] = ts
    if a.checkpoint:
        try:
            import torch

            torch.set_num_threads(1)
            sys.path.insert(0, "training")
            from robohitch_training.export import load_checkpoint
            from robohitch_training.model import ExportWrapper

            m = ExportWrapper(load_checkpoint(a.checkpoint)).eval()
            inp = [torch.from_numpy(feed[k]) for k in ("rgb", "keypoints", "keypoint_uv")]
            with torch.no_grad():
                for _ in range(a.warmup):
                    m(*inp)
                ts = []
                for _ in range(a.reps):
                    t0 = time.perf_counter_ns()
                    m(*inp)
                    ts.append(time.perf_counter_ns() - t0)
            out["pytorch-eager"] = ts
        except Exception as e:  # a peer that cannot run is reported, not fatal
            out["pytorch-eager"] = f"skipped: {e}"
    print(json.dumps(out))


if __name__ == "__main__":
    main()
