"""Training: pretrain the GAE (set reconstruction) and the CAE (image reconstruction), then
train the whole policy by behaviour cloning with λ = (pick 2, rotation 1, place 2) plus done,
Adam 5e-4, batch 8, an 80/20 split by episode stratified crossed/uncrossed. Writes the
checkpoint, the ONNX export, the model card, curves (CSV + PNG) and metrics.

    python -m robohitch_training.train --config training/configs/d.toml --data DIR [--out DIR]
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, asdict, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from . import data as D
from .model import ModelConfig, RoboHitchPolicy, chamfer, N_K


@dataclass
class TrainConfig:
    seed: int = 0
    epochs: int = 40
    pretrain_gae_epochs: int = 4
    pretrain_cae_epochs: int = 3
    batch: int = 8
    lr: float = 5e-4
    lambda_pick: float = 2.0
    lambda_rot: float = 1.0
    lambda_place: float = 2.0
    lambda_done: float = 1.0
    place_sigma_cells: float = 1.5
    train_frac: float = 0.8
    split_seed: int = 0
    augment: bool = True
    threads: int = 0  # 0 = every core
    device: str = "cpu"
    max_minutes: float = 0.0  # 0 = no time limit; otherwise stop after the epoch that passes it
    eval_every: int = 1


@dataclass
class Experiment:
    name: str
    model: ModelConfig
    train: TrainConfig

    @staticmethod
    def load(path: Path) -> "Experiment":
        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise SystemExit(f"{path}: {e}")
        unknown = set(raw) - {"name", "model", "train"}
        if unknown:
            raise SystemExit(f"{path}: unknown sections {sorted(unknown)}")
        t_unknown = set(raw.get("train", {})) - set(TrainConfig.__dataclass_fields__)
        if t_unknown:
            raise SystemExit(f"{path}: unknown [train] keys {sorted(t_unknown)}")
        try:
            m = ModelConfig.from_json(raw.get("model", {}))
            m.check()
        except (ValueError, TypeError) as e:
            raise SystemExit(f"{path}: [model]: {e}")
        return Experiment(name=raw.get("name", Path(path).stem), model=m, train=TrainConfig(**raw.get("train", {})))


def set_seed(seed: int) -> None:
    np.random.seed(seed)
    torch.manual_seed(seed)


def check_space(m: ModelConfig, s: D.CompactSet, where: str) -> None:
    a = s.action_space
    got = (a.rotation_bins, tuple(a.place_cells), a.place_cell_px, tuple(a.place_origin_px))
    want = (m.rotation_bins, tuple(m.place_cells), m.place_cell_px, tuple(m.place_origin_px))
    if got != want:
        raise D.DatasetError(f"{where}: the data's action space (N_r, cells, cell px, origin) = {got}, the model's = {want}")


class Batches:
    """Minibatches of (augmented) samples as tensors."""

    def __init__(self, s: D.CompactSet, idx: np.ndarray, batch: int, rng: np.random.Generator, augment: bool, sigma_cells: float, device: str = "cpu"):
        self.s, self.idx, self.batch, self.rng, self.device = s, idx, batch, rng, torch.device(device)
        self.aug = D.Augment(rng) if augment else None
        self.sigma = sigma_cells
        w, h = s.action_space.place_cells
        self.h, self.w = h, w
        self.yy = np.arange(h, dtype=np.float32)[:, None]
        self.xx = np.arange(w, dtype=np.float32)[None, :]

    def place_target(self, cell) -> np.ndarray:
        if cell[0] < 0:
            return np.zeros((self.h, self.w), np.float32)
        g = np.exp(-((self.yy - cell[0]) ** 2 + (self.xx - cell[1]) ** 2) / (2 * self.sigma**2))
        return (g / g.sum()).astype(np.float32)

    def __len__(self):
        return math.ceil(len(self.idx) / self.batch)

    def epoch(self, shuffle: bool):
        order = self.rng.permutation(self.idx) if shuffle else self.idx
        for k in range(0, len(order), self.batch):
            yield self.make(order[k : k + self.batch])

    def make(self, ids):
        imgs, kps, uvs, picks = [], [], [], []
        for i in ids:
            img, kp, uv, pick = self.aug(self.s, i) if self.aug else D.plain(self.s, i)
            imgs.append(img)
            kps.append(kp)
            uvs.append(uv)
            picks.append(pick)
        s = self.s
        b = {
            "img": torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(),
            "kp": torch.from_numpy(np.stack(kps)),
            "uv": torch.from_numpy(np.stack(uvs)),
            "pick": torch.tensor(picks, dtype=torch.long),
            "rot": torch.from_numpy(s.rotation[ids]),
            "cell": torch.from_numpy(s.place_cell[ids]),
            "place": torch.from_numpy(np.stack([self.place_target(s.place_cell[i]) for i in ids])),
            "done": torch.from_numpy(s.done[ids]).float(),
        }
        return {k: v.to(self.device) for k, v in b.items()}


def losses(model: RoboHitchPolicy, b: dict, t: TrainConfig):
    act = b["done"] < 0.5
    pick_lbl = b["pick"].clamp(min=0)
    rot_lbl = b["rot"].clamp(min=0)
    pick_oh = F.one_hot(pick_lbl, N_K).float()
    rot_oh = F.one_hot(rot_lbl, model.c.rotation_bins).float()
    pick_logits, rot_logits, place_logits, done_logit = model(b["img"], b["kp"], b["uv"], pick_oh, rot_oh)
    n_act = act.sum().clamp(min=1)
    l_pick = (F.cross_entropy(pick_logits, pick_lbl, reduction="none") * act).sum() / n_act
    l_rot = (F.cross_entropy(rot_logits, rot_lbl, reduction="none") * act).sum() / n_act
    logp = F.log_softmax(place_logits.flatten(1), -1)
    l_place = (-(b["place"].flatten(1) * logp).sum(-1) * act).sum() / n_act
    l_done = F.binary_cross_entropy_with_logits(done_logit, b["done"])
    total = t.lambda_pick * l_pick + t.lambda_rot * l_rot + t.lambda_place * l_place + t.lambda_done * l_done
    return total, {"pick": l_pick.item(), "rot": l_rot.item(), "place": l_place.item(), "done": l_done.item(), "total": total.item()}


@torch.no_grad()
def evaluate(model: RoboHitchPolicy, s: D.CompactSet, idx: np.ndarray, t: TrainConfig) -> dict:
    """Offline metrics on `idx` (no augmentation). The rotation and place are those the exported
    model outputs: conditioned on its own arg-max pick (and rotation)."""
    model.eval()
    bs = Batches(s, idx, 32, np.random.default_rng(0), False, t.place_sigma_cells, t.device)
    a = s.action_space
    rec = {k: [] for k in ("pick_ok", "pick_2cm", "rot_exact", "rot_pm1", "rot_exact_lbl", "place_px", "place_px_lbl", "done_ok", "is_act")}
    sums = {"pick": 0.0, "rot": 0.0, "place": 0.0, "done": 0.0, "total": 0.0}
    nb = 0
    for b in bs.epoch(False):
        _, parts = losses(model, b, t)
        for k in sums:
            sums[k] += parts[k]
        nb += 1
        pick_logits, rot_logits, place_logits, done_logit = model(b["img"], b["kp"], b["uv"])
        pick_lbl = b["pick"].clamp(min=0)
        _, rot_l, place_l, _ = model(b["img"], b["kp"], b["uv"], F.one_hot(pick_lbl, N_K).float(), F.one_hot(b["rot"].clamp(min=0), a.rotation_bins).float())
        pk = pick_logits.argmax(-1)
        kp = b["kp"]
        d_pick = (kp[torch.arange(len(pk)), pk] - kp[torch.arange(len(pk)), pick_lbl]).norm(dim=-1)
        rb = rot_logits.argmax(-1)
        w = a.place_cells[0]
        for name, pl in (("place_px", place_logits), ("place_px_lbl", place_l)):
            cell = pl.flatten(1).argmax(-1)
            r, c = (cell // w).float(), (cell % w).float()
            du = (c - b["cell"][:, 1].float()) * a.place_cell_px
            dv = (r - b["cell"][:, 0].float()) * a.place_cell_px
            rec[name] += (du**2 + dv**2).sqrt().tolist()
        rec["pick_ok"] += (pk == b["pick"]).tolist()
        rec["pick_2cm"] += (d_pick <= 0.02).tolist()
        rec["rot_exact"] += (rb == b["rot"]).tolist()
        rec["rot_pm1"] += ((rb - b["rot"]).abs() <= 1).tolist()
        rec["rot_exact_lbl"] += (rot_l.argmax(-1) == b["rot"]).tolist()
        rec["done_ok"] += ((done_logit > 0) == (b["done"] > 0.5)).tolist()
        rec["is_act"] += (b["done"] < 0.5).tolist()
    act = np.array(rec["is_act"], bool)
    m = lambda k: float(np.mean(np.array(rec[k], dtype=np.float64)[act])) if act.any() else float("nan")
    out = {f"loss_{k}": v / max(nb, 1) for k, v in sums.items()}
    out.update({
        "samples": int(len(idx)),
        "action_samples": int(act.sum()),
        "pick_top1": m("pick_ok"),
        "pick_within_2cm": m("pick_2cm"),
        "rotation_exact": m("rot_exact"),
        "rotation_within_1": m("rot_pm1"),
        "rotation_exact_given_label_pick": m("rot_exact_lbl"),
        "place_error_median_px": float(np.median(np.array(rec["place_px"])[act])) if act.any() else float("nan"),
        "place_error_median_px_given_labels": float(np.median(np.array(rec["place_px_lbl"])[act])) if act.any() else float("nan"),
        "done_accuracy": float(np.mean(rec["done_ok"])),
    })
    model.train()
    return out


def pretrain(model: RoboHitchPolicy, s: D.CompactSet, idx: np.ndarray, t: TrainConfig, rng, log) -> dict:
    """Self-supervised pretraining of the encoders (paper §V-A)."""
    hist = {}
    if model.use_pt and t.pretrain_gae_epochs > 0:
        opt = torch.optim.Adam(model.gae.parameters(), lr=t.lr)
        bs = Batches(s, idx, t.batch, rng, t.augment, t.place_sigma_cells, t.device)
        curve = []
        for ep in range(t.pretrain_gae_epochs):
            tot = 0.0
            for b in tqdm(bs.epoch(True), total=len(bs), desc=f"GAE pretrain {ep + 1}/{t.pretrain_gae_epochs}", leave=False, file=sys.stderr, disable=not sys.stderr.isatty()):
                nodes, pos, _ = model.node_features(b["kp"], b["uv"])
                loss = chamfer(model.gae.reconstruct(model.gae(nodes, pos)), nodes)
                opt.zero_grad()
                loss.backward()
                opt.step()
                tot += loss.item()
            curve.append(tot / len(bs))
            log(f"[pretrain] GAE epoch {ep + 1}: chamfer {curve[-1]:.4f}")
        hist["gae_chamfer"] = curve
    if model.use_rgb and t.pretrain_cae_epochs > 0:
        opt = torch.optim.Adam(model.cae.parameters(), lr=t.lr)
        bs = Batches(s, idx, t.batch, rng, t.augment, t.place_sigma_cells, t.device)
        curve = []
        for ep in range(t.pretrain_cae_epochs):
            tot = 0.0
            for b in tqdm(bs.epoch(True), total=len(bs), desc=f"CAE pretrain {ep + 1}/{t.pretrain_cae_epochs}", leave=False, file=sys.stderr, disable=not sys.stderr.isatty()):
                rec = model.cae.dec(model.cae(b["img"]))
                loss = F.mse_loss(rec, b["img"])
                opt.zero_grad()
                loss.backward()
                opt.step()
                tot += loss.item()
            curve.append(tot / len(bs))
            log(f"[pretrain] CAE epoch {ep + 1}: mse {curve[-1]:.5f}")
        hist["cae_mse"] = curve
    return hist


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}: {cpu}, {os.cpu_count()} CPUs, torch {torch.__version__} ({torch.get_num_threads()} threads)"


def plot_curves(curves: dict[str, list[dict]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, rows in curves.items():
        ep = [r["epoch"] for r in rows]
        ax[0].plot(ep, [r["train_total"] for r in rows], label=f"{name} train")
        ax[1].plot(ep, [r["val_loss_total"] for r in rows], label=f"{name} validation")
    for a, t in zip(ax, ("training loss", "validation loss")):
        a.set_xlabel("epoch")
        a.set_ylabel("loss (2·pick + rot + 2·place + done)")
        a.set_title(t)
        a.set_yscale("log")
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def train(exp: Experiment, data_paths: list[Path], out: Path, log=print, compact_out: Path | None = None) -> dict:
    t, mc = exp.train, exp.model
    set_seed(t.seed)
    torch.set_num_threads(t.threads or os.cpu_count() or 1)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    s = D.load(data_paths if len(data_paths) > 1 else data_paths[0], image_scale=mc.image_scale, rotation_bins=mc.rotation_bins, log=log)
    check_space(mc, s, ", ".join(map(str, data_paths)))
    if compact_out:
        s.save(compact_out)
        log(f"[data] compact training copy: {compact_out} ({compact_out.stat().st_size / 1e6:.1f} MB)")
    tr, va = D.split_by_episode(s, t.train_frac, t.split_seed)
    if len(tr) == 0:
        raise D.DatasetError(f"{data_paths}: no training samples after the split")
    log(f"[split] {len(np.unique(s.episode[tr]))} train / {len(np.unique(s.episode[va]))} validation episodes ({len(tr)} / {len(va)} samples); seed {t.seed}, split seed {t.split_seed}")
    rng = np.random.default_rng(t.seed)
    model = RoboHitchPolicy(mc).to(t.device)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"[model] {exp.name}: variant {mc.variant}, {n_params / 1e3:.1f} k parameters, images {mc.image_hw[1]}×{mc.image_hw[0]}, N_r {mc.rotation_bins}, place {mc.place_cells[0]}×{mc.place_cells[1]} cells")
    pre = pretrain(model, s, tr, t, rng, log)
    opt = torch.optim.Adam(model.parameters(), lr=t.lr)
    bs = Batches(s, tr, t.batch, rng, t.augment, t.place_sigma_cells, t.device)
    rows: list[dict] = []
    best = None
    t_train = time.time()
    for ep in range(1, t.epochs + 1):
        model.train()
        sums, nb = {}, 0
        bar = tqdm(bs.epoch(True), total=len(bs), desc=f"{exp.name} epoch {ep}/{t.epochs}", file=sys.stderr, leave=False, disable=not sys.stderr.isatty())
        for b in bar:
            loss, parts = losses(model, b, t)
            opt.zero_grad()
            loss.backward()
            opt.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            nb += 1
            bar.set_postfix(loss=f"{sums['total'] / nb:.3f}")
        row = {"epoch": ep, **{f"train_{k}": v / nb for k, v in sums.items()}, "elapsed_s": time.time() - t0}
        if len(va) and (ep % t.eval_every == 0 or ep == t.epochs):
            row.update({f"val_{k}": v for k, v in evaluate(model, s, va, t).items()})
        else:
            row.update({"val_loss_total": float("nan")})
        rows.append(row)
        per_ep = (time.time() - t_train) / ep
        log(
            f"[train] {exp.name} epoch {ep}/{t.epochs}: loss {row['train_total']:.3f} (val {row.get('val_loss_total', float('nan')):.3f}), "
            f"pick {row.get('val_pick_top1', float('nan')):.3f}, rot {row.get('val_rotation_exact', float('nan')):.3f}, place {row.get('val_place_error_median_px', float('nan')):.1f} px, "
            f"done {row.get('val_done_accuracy', float('nan')):.3f}; {per_ep:.0f} s/epoch, ETA {per_ep * (t.epochs - ep) / 60:.1f} min"
        )
        if t.max_minutes and (time.time() - t_train) / 60 > t.max_minutes:
            log(f"[train] time limit {t.max_minutes} min reached after epoch {ep}")
            break
    train_s = time.time() - t0
    final = evaluate(model, s, va, t) if len(va) else {}
    with open(out / f"{exp.name}_curves.csv", "w", newline="") as f:
        keys = sorted({k for r in rows for k in r})
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    plot_curves({exp.name: rows}, out / f"{exp.name}_loss.png", f"RoboHitch policy {exp.name} (variant {mc.variant})")
    ckpt = out / f"{exp.name}.pt"
    model.cpu()
    torch.save({"model_config": mc.to_json(), "state_dict": model.state_dict(), "experiment": exp.name}, ckpt)
    result = {
        "experiment": exp.name,
        "variant": mc.variant,
        "model_config": mc.to_json(),
        "train_config": asdict(t),
        "parameters": n_params,
        "data": {
            "sources": s.sources,
            "episodes": int(len(s.episodes())),
            "episode_seeds": [int(x) for x in s.episodes()],
            "samples": int(len(s)),
            "train_episodes": [int(x) for x in np.unique(s.episode[tr])],
            "validation_episodes": [int(x) for x in np.unique(s.episode[va])],
            "train_samples": int(len(tr)),
            "validation_samples": int(len(va)),
        },
        "pretraining": pre,
        "epochs_run": len(rows),
        "curves": rows,
        "validation": final,
        "training_time_s": train_s,
        "machine": machine(),
        "commit": git_commit(),
        "checkpoint": str(ckpt),
    }
    (out / f"{exp.name}_result.json").write_text(json.dumps(result, indent=1))
    log(f"[done] {exp.name}: {train_s / 60:.1f} min; validation {json.dumps({k: round(v, 4) for k, v in final.items() if isinstance(v, float)})}")
    return result


def ship(result: dict, exp: Experiment, out_dir: Path, models: Path, data_paths: list[Path], log=print) -> dict:
    """Exports the trained model to `models/<name>.onnx` with its checkpoint, loss PNG and model
    card `<name>.json` (data, offline metrics, parity ONNX Runtime vs PyTorch on held-out
    observations, permutation check, training time, machine, commit)."""
    import shutil

    from . import export as E

    models.mkdir(parents=True, exist_ok=True)
    model = E.load_checkpoint(Path(result["checkpoint"]))
    onnx_path = models / f"{exp.name}.onnx"
    E.export(model, onnx_path, {"experiment": exp.name, "commit": result["commit"], "trained_on": {"episodes": result["data"]["episodes"], "samples": result["data"]["samples"]}})
    shutil.copy(result["checkpoint"], models / f"{exp.name}.pt")
    png = out_dir / f"{exp.name}_loss.png"
    if png.exists():
        shutil.copy(png, models / f"{exp.name}_loss.png")
    # Parity and permutation on held-out observations (the validation episodes' step files).
    val = set(result["data"]["validation_episodes"])
    dirs = []
    for src in data_paths:
        if Path(src).suffix == ".npz":
            continue
        for ep in sorted(Path(src).rglob("episode.json")):
            try:
                if json.loads(ep.read_text())["summary"]["seed"] in val:
                    dirs.append(ep.parent)
            except (OSError, KeyError, json.JSONDecodeError):
                continue
    samples = E.samples_from(dirs or None, 50)
    par = E.parity(model, onnx_path, samples)
    sess = E.session(onnx_path)
    perm_onnx = E.permutation_check(lambda r, k, u: E.run_onnx(sess, r, k, u), samples[:10])
    perm_torch = E.permutation_check(lambda r, k, u: E.run_torch(model, r, k, u), samples[:10])
    t0 = time.perf_counter()
    for r, k, u in samples[:20]:
        E.run_onnx(sess, r, k, u)
    ort_ms = (time.perf_counter() - t0) / max(1, len(samples[:20])) * 1e3
    c = exp.model
    card = {
        "name": exp.name,
        "format": "robohitch-policy-card",
        "onnx": onnx_path.name,
        "checkpoint": f"{exp.name}.pt",
        "variant": c.variant,
        "interface": {
            "inputs": {"rgb": "uint8 [1, 480, 640, 3]", "keypoints": "float32 [1, 20, 3] base frame, m", "keypoint_uv": "float32 [1, 20, 2] px"},
            "outputs": {"pick_logits": "float32 [1, 20]", "rotation_logits": f"float32 [1, {c.rotation_bins}]", "place_logits": f"float32 [1, {c.place_cells[1]}, {c.place_cells[0]}]", "done_logit": "float32 [1]"},
            "opset": E.OPSET,
        },
        "action_space": {"rotation_bins": c.rotation_bins, "rotation_centres_deg": [round(-90 + b * 180 / (c.rotation_bins - 1), 3) for b in range(c.rotation_bins)], "place_cells": list(c.place_cells), "place_cell_px": c.place_cell_px, "place_origin_px": list(c.place_origin_px), "image_scale": c.image_scale},
        "model_config": c.to_json(),
        "train_config": result["train_config"],
        "parameters": result["parameters"],
        "data": result["data"],
        "offline_validation": result["validation"],
        "parity_onnxruntime_vs_pytorch": par,
        "permutation_max_deviation": {"onnx": perm_onnx, "pytorch": perm_torch},
        "onnxruntime_python_ms_per_run_1_thread": ort_ms,
        "training_time_s": result["training_time_s"],
        "epochs_run": result["epochs_run"],
        "machine": result["machine"],
        "commit": result["commit"],
        "date": time.strftime("%Y-%m-%d"),
    }
    (models / f"{exp.name}.json").write_text(json.dumps(card, indent=1))
    log(f"[ship] {onnx_path} ({onnx_path.stat().st_size / 1e6:.1f} MB): parity {par['max_abs_diff']}, arg-max identical {par['argmax_identical']}/{par['samples']}, permutation {perm_onnx:.2e}")
    return card


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="hitch demos directories, or one compact .npz")
    ap.add_argument("--out", type=Path, default=Path("runs/training"))
    ap.add_argument("--epochs", type=int, help="override [train] epochs")
    ap.add_argument("--device", default=None)
    ap.add_argument("--compact-out", type=Path, help="also write the compact training copy here")
    ap.add_argument("--ship", type=Path, metavar="DIR", help="export the trained model, checkpoint, loss PNG and model card into DIR (models/)")
    args = ap.parse_args(argv)
    exp = Experiment.load(args.config)
    if args.epochs is not None:
        exp.train.epochs = args.epochs
    if args.device:
        exp.train.device = args.device
    try:
        result = train(exp, args.data, args.out, compact_out=args.compact_out)
        if args.ship:
            ship(result, exp, args.out, args.ship, args.data)
    except D.DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
