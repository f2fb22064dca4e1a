"""Demonstrations → training samples.

A *source* is a directory `hitch demos` wrote (docs/demos-format.md, version 2) or a directory of
such directories. `load_demos` reads every complete episode (its `episode.json` exists) that
formed and held, and turns each observation into one sample:

- an action step (the expert's action was in the policy's action space, `quantized`): the pick
  label (index of the nearest keypoint), the rotation bin, the place cell, done = 0;
- the episode's last observation: done = 1, no action labels.

The RGB image is kept at the policy's resolution (average of `scale`×`scale` blocks, what the
model's own graph does to the 640×480 frame, rounded to uint8). A `CompactSet` holds all of it in
a few arrays and is written to / read from one `.npz` (the compact training copy), so retraining
needs no cell.
"""
from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

N_KEYPOINTS = 20
IMAGE_H, IMAGE_W = 480, 640
FORMAT = "robohitch-demos"
FORMAT_VERSION = 2
COMPACT_FORMAT = "robohitch-compact"
# Episode ids of relabelled (DAgger) episodes: their seed plus this.
RELABELLED_EPISODE_OFFSET = 10_000_000


class DatasetError(Exception):
    """A dataset that cannot be used, naming the file and what is wrong with it."""


@dataclass
class ActionSpace:
    rotation_bins: int
    place_cell_px: float
    place_origin_px: tuple[float, float]
    place_cells: tuple[int, int]  # W, H
    place_height_m: float

    @staticmethod
    def from_json(d: dict, where: str) -> "ActionSpace":
        try:
            return ActionSpace(
                rotation_bins=int(d["rotation_bins"]),
                place_cell_px=float(d["place_cell_px"]),
                place_origin_px=(float(d["place_origin_px"][0]), float(d["place_origin_px"][1])),
                place_cells=(int(d["place_cells"][0]), int(d["place_cells"][1])),
                place_height_m=float(d["place_height_m"]),
            )
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise DatasetError(f"{where}: bad action_space {d!r}: {e}") from e

    def to_json(self) -> dict:
        return {
            "rotation_bins": self.rotation_bins,
            "place_cell_px": self.place_cell_px,
            "place_origin_px": list(self.place_origin_px),
            "place_cells": list(self.place_cells),
            "place_height_m": self.place_height_m,
        }

    def theta_of_bin(self, b: int) -> float:
        return -math.pi / 2 + b * math.pi / (self.rotation_bins - 1)

    def pixel_of_cell(self, row: float, col: float) -> tuple[float, float]:
        s = self.place_cell_px
        return (self.place_origin_px[0] + (col + 0.5) * s, self.place_origin_px[1] + (row + 0.5) * s)


def pool_image(rgb: np.ndarray, scale: int) -> np.ndarray:
    """Average of scale×scale blocks, rounded to uint8: (480, 640, 3) → (480/s, 640/s, 3)."""
    h, w, c = rgb.shape
    x = rgb.reshape(h // scale, scale, w // scale, scale, c).astype(np.float32).mean(axis=(1, 3))
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


@dataclass
class CompactSet:
    """All samples of a dataset, as arrays (N samples)."""

    action_space: ActionSpace
    image_scale: int
    rgb: np.ndarray  # (N, H/s, W/s, 3) uint8
    keypoints: np.ndarray  # (N, 20, 3) float32, base frame, m
    keypoint_uv: np.ndarray  # (N, 20, 2) float32, px
    base_from_camera: np.ndarray  # (N, 4, 4) float64
    intrinsics: np.ndarray  # (N, 4) float64: fx fy cx cy
    pick: np.ndarray  # (N,) int64, -1 on done steps
    rotation: np.ndarray  # (N,) int64, -1 on done steps
    place_cell: np.ndarray  # (N, 2) int64 row, col; -1 on done steps
    place_uv: np.ndarray  # (N, 2) float32, the expert's own place pixel (NaN on done steps)
    done: np.ndarray  # (N,) int64
    episode: np.ndarray  # (N,) int64: the episode's seed
    crossed: np.ndarray  # (N,) bool: the episode's stratum
    step: np.ndarray  # (N,) int64
    phase: np.ndarray  # (N,) <U12
    sources: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.pick)

    def subset(self, idx: np.ndarray) -> "CompactSet":
        arrays = {k: getattr(self, k)[idx] for k in ARRAY_FIELDS}
        return CompactSet(action_space=self.action_space, image_scale=self.image_scale, sources=self.sources, **arrays)

    def episodes(self) -> np.ndarray:
        return np.unique(self.episode)

    def save(self, path: Path) -> None:
        meta = {"format": COMPACT_FORMAT, "version": 1, "action_space": self.action_space.to_json(), "image_scale": self.image_scale, "sources": self.sources}
        tmp = Path(str(path) + ".tmp.npz")
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **{k: getattr(self, k) for k in ARRAY_FIELDS})
        tmp.rename(path)

    @staticmethod
    def load(path: Path) -> "CompactSet":
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != COMPACT_FORMAT:
                raise DatasetError(f"{path}: not a compact training copy (format {meta.get('format')!r})")
            arrays = {k: z[k] for k in ARRAY_FIELDS}
        except DatasetError:
            raise
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as e:
            raise DatasetError(f"{path}: unreadable compact training copy: {e}") from e
        s = CompactSet(action_space=ActionSpace.from_json(meta["action_space"], str(path)), image_scale=int(meta["image_scale"]), sources=meta.get("sources", []), **arrays)
        s.validate(str(path))
        return s

    def validate(self, where: str) -> None:
        n = len(self.pick)
        want = {
            "rgb": (n, IMAGE_H // self.image_scale, IMAGE_W // self.image_scale, 3),
            "keypoints": (n, N_KEYPOINTS, 3),
            "keypoint_uv": (n, N_KEYPOINTS, 2),
            "base_from_camera": (n, 4, 4),
            "intrinsics": (n, 4),
            "place_cell": (n, 2),
        }
        for k, shape in want.items():
            if getattr(self, k).shape != shape:
                raise DatasetError(f"{where}: {k} has shape {getattr(self, k).shape}, expected {shape}")
        a = self.action_space
        act = self.done == 0
        if np.any(self.pick[act] < 0) or np.any(self.pick[act] >= N_KEYPOINTS):
            raise DatasetError(f"{where}: a pick label outside 0..{N_KEYPOINTS}")
        if np.any(self.rotation[act] < 0) or np.any(self.rotation[act] >= a.rotation_bins):
            raise DatasetError(f"{where}: a rotation label outside 0..{a.rotation_bins} (N_r = {a.rotation_bins})")
        w, h = a.place_cells
        if np.any(self.place_cell[act, 0] >= h) or np.any(self.place_cell[act, 1] >= w) or np.any(self.place_cell[act] < 0):
            raise DatasetError(f"{where}: a place cell outside the {w}×{h} grid")
        if not (np.isfinite(self.keypoints).all() and np.isfinite(self.keypoint_uv).all()):
            raise DatasetError(f"{where}: non-finite keypoints")


ARRAY_FIELDS = [
    "rgb", "keypoints", "keypoint_uv", "base_from_camera", "intrinsics", "pick", "rotation", "place_cell", "place_uv", "done", "episode", "crossed", "step", "phase",
]


def _read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except FileNotFoundError as e:
        raise DatasetError(f"{p}: missing") from e
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p}: not readable JSON: {e}") from e


def _episode_dirs(source: Path) -> list[Path]:
    if not source.is_dir():
        raise DatasetError(f"{source}: not a directory")
    if (source / "episode.json").is_file():
        return [source]
    eps = sorted(p.parent for p in source.glob("episode_*/episode.json"))
    if not eps:
        eps = sorted(p.parent for p in source.glob("*/episode_*/episode.json"))
    if not eps:
        raise DatasetError(f"{source}: no episodes (no episode_*/episode.json under it)")
    return eps


def _step_arrays(path: Path) -> dict:
    try:
        z = np.load(path, allow_pickle=False)
        return {k: z[k] for k in ("rgb", "keypoints", "keypoint_pixels", "base_from_camera")}
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing step file") from e
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise DatasetError(f"{path}: unreadable step file: {e}") from e


def load_demos(sources: list[Path], image_scale: int = 4, only_successful: bool = True, rotation_bins: int | None = None, log=print) -> CompactSet:
    """Reads episodes into a CompactSet. Episodes must share one action space; `rotation_bins`,
    when given, must match it (a mismatched N_r is an error naming the file)."""
    space: ActionSpace | None = None
    space_from = ""
    cols = {k: [] for k in ARRAY_FIELDS}
    kept = skipped = 0
    seen_seeds: set[int] = set()
    srcs = []
    for src in sources:
        src = Path(src)
        srcs.append(str(src))
        for d in _episode_dirs(src):
            ep_path = d / "episode.json"
            ep = _read_json(ep_path)
            if ep.get("format") != FORMAT or ep.get("version") != FORMAT_VERSION:
                raise DatasetError(f"{ep_path}: format {ep.get('format')!r} version {ep.get('version')!r}, expected {FORMAT!r} {FORMAT_VERSION}")
            a = ActionSpace.from_json(ep.get("action_space", {}), str(ep_path))
            if space is None:
                space, space_from = a, str(ep_path)
                if rotation_bins is not None and a.rotation_bins != rotation_bins:
                    raise DatasetError(f"{ep_path}: N_r = {a.rotation_bins} in the data, {rotation_bins} wanted")
            elif a != space:
                raise DatasetError(f"{ep_path}: action space {a} differs from {space_from}'s {space}")
            summ = ep["summary"]
            # States a policy visited, relabelled by the expert (`hitch dagger`): every labelled
            # state counts, whatever the trial's outcome; their episodes are numbered apart.
            relabelled = ep.get("relabelled_by") == "expert"
            if only_successful and not relabelled and not (summ.get("formed") and summ.get("holds") is not False):
                skipped += 1
                continue
            seed = int(summ["seed"]) + (RELABELLED_EPISODE_OFFSET if relabelled else 0)
            if seed in seen_seeds:
                raise DatasetError(f"{ep_path}: seed {seed} appears twice in the sources")
            seen_seeds.add(seed)
            K = ep["image"]["intrinsics"]
            k4 = np.array([K["fx_px"], K["fy_px"], K["cx_px"], K["cy_px"]], dtype=np.float64)
            crossed = summ["stratum"] == "crossed"
            steps = ep["steps"]
            for s in steps:
                a_ = s.get("action")
                done = bool(s["done"])
                if s["keypoint_status"] != "valid" or s["keypoint_count"] != N_KEYPOINTS:
                    continue
                if not done and (a_ is None or not a_.get("quantized")):
                    continue
                z = _step_arrays(d / s["observation"])
                if z["rgb"].shape != (IMAGE_H, IMAGE_W, 3) or z["keypoints"].shape != (N_KEYPOINTS, 3):
                    raise DatasetError(f"{d / s['observation']}: rgb {z['rgb'].shape}, keypoints {z['keypoints'].shape}")
                cols["rgb"].append(pool_image(z["rgb"], image_scale))
                cols["keypoints"].append(z["keypoints"].astype(np.float32))
                cols["keypoint_uv"].append(z["keypoint_pixels"].astype(np.float32))
                cols["base_from_camera"].append(z["base_from_camera"].astype(np.float64))
                cols["intrinsics"].append(k4)
                if done:
                    cols["pick"].append(-1)
                    cols["rotation"].append(-1)
                    cols["place_cell"].append([-1, -1])
                    cols["place_uv"].append([np.nan, np.nan])
                else:
                    cols["pick"].append(int(a_["pick_index"]))
                    cols["rotation"].append(int(a_["rotation_bin"]))
                    cols["place_cell"].append([int(a_["place_cell"][0]), int(a_["place_cell"][1])])
                    uv = a_.get("expert_place_pixel_uv") or a_["place_pixel_uv"]
                    cols["place_uv"].append([float(uv[0]), float(uv[1])])
                cols["done"].append(int(done))
                cols["episode"].append(seed)
                cols["crossed"].append(crossed)
                cols["step"].append(int(s["index"]))
                cols["phase"].append("done" if done else a_["phase"])
            kept += 1
    if space is None or not cols["pick"]:
        raise DatasetError(f"{', '.join(srcs)}: no usable samples ({kept} episodes kept, {skipped} not formed and held)")
    log(f"[data] {kept} episodes ({skipped} not formed and held skipped), {len(cols['pick'])} samples from {', '.join(srcs)}")
    arr = {
        "rgb": np.stack(cols["rgb"]),
        "keypoints": np.stack(cols["keypoints"]),
        "keypoint_uv": np.stack(cols["keypoint_uv"]),
        "base_from_camera": np.stack(cols["base_from_camera"]),
        "intrinsics": np.stack(cols["intrinsics"]),
        "pick": np.array(cols["pick"], dtype=np.int64),
        "rotation": np.array(cols["rotation"], dtype=np.int64),
        "place_cell": np.array(cols["place_cell"], dtype=np.int64),
        "place_uv": np.array(cols["place_uv"], dtype=np.float32),
        "done": np.array(cols["done"], dtype=np.int64),
        "episode": np.array(cols["episode"], dtype=np.int64),
        "crossed": np.array(cols["crossed"], dtype=bool),
        "step": np.array(cols["step"], dtype=np.int64),
        "phase": np.array(cols["phase"], dtype="<U12"),
    }
    s = CompactSet(action_space=space, image_scale=image_scale, sources=srcs, **arr)
    s.validate(", ".join(srcs))
    return s


def load(path: Path | list[Path], image_scale: int = 4, rotation_bins: int | None = None, log=print) -> CompactSet:
    """A compact copy (`.npz`) or demonstration directories."""
    paths = [Path(p) for p in (path if isinstance(path, list) else [path])]
    if len(paths) == 1 and paths[0].suffix == ".npz":
        s = CompactSet.load(paths[0])
        if rotation_bins is not None and s.action_space.rotation_bins != rotation_bins:
            raise DatasetError(f"{paths[0]}: N_r = {s.action_space.rotation_bins} in the data, {rotation_bins} wanted")
        if s.image_scale != image_scale:
            raise DatasetError(f"{paths[0]}: images at 1/{s.image_scale}, the model wants 1/{image_scale}")
        log(f"[data] {len(s.episodes())} episodes, {len(s)} samples from {paths[0]}")
        return s
    return load_demos(paths, image_scale=image_scale, rotation_bins=rotation_bins, log=log)


def split_by_episode(s: CompactSet, train_frac: float = 0.8, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices of an 80/20 split by episode, stratified crossed/uncrossed."""
    rng = np.random.default_rng(seed)
    train_eps, test_eps = [], []
    for crossed in (False, True):
        eps = np.unique(s.episode[s.crossed == crossed])
        eps = eps[rng.permutation(len(eps))]
        n_train = int(round(train_frac * len(eps)))
        # Both sides get each stratum when it has two episodes or more; a single one trains.
        n_train = min(max(n_train, 1), len(eps) - 1) if len(eps) >= 2 else len(eps)
        train_eps += list(eps[:n_train])
        test_eps += list(eps[n_train:])
    tr = np.flatnonzero(np.isin(s.episode, train_eps))
    te = np.flatnonzero(np.isin(s.episode, test_eps))
    return tr, te


def project(base_from_camera: np.ndarray, k4: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    """Pixels of base-frame points (pinhole; the sim camera has no distortion)."""
    R, t = base_from_camera[:3, :3], base_from_camera[:3, 3]
    pc = (p_base - t) @ R  # camera ← base: Rᵀ (p − t)
    z = np.maximum(pc[..., 2:3], 1e-6)
    return np.concatenate([k4[0] * pc[..., 0:1] / z + k4[2], k4[1] * pc[..., 1:2] / z + k4[3]], axis=-1)


class Augment:
    """Label-preserving augmentation: a fresh keypoint order (pick label re-indexed), keypoint
    jitter with the pixels moved to match (projected through the sample's camera), photometric
    jitter (gain, per-channel tint, offset, noise). No geometric image change: the camera's pose
    to the pole is fixed."""

    def __init__(self, rng: np.random.Generator, jitter_m: float = 0.0025, gain: float = 0.15, tint: float = 0.06, offset: float = 0.04, noise: float = 0.015):
        self.rng, self.jitter_m, self.gain, self.tint, self.offset, self.noise = rng, jitter_m, gain, tint, offset, noise

    def __call__(self, s: CompactSet, i: int):
        r = self.rng
        perm = r.permutation(N_KEYPOINTS)
        kp = s.keypoints[i][perm].astype(np.float64)
        uv = s.keypoint_uv[i][perm].astype(np.float64)
        if self.jitter_m > 0:
            d = r.normal(0.0, self.jitter_m, size=kp.shape)
            before = project(s.base_from_camera[i], s.intrinsics[i], kp)
            after = project(s.base_from_camera[i], s.intrinsics[i], kp + d)
            kp = kp + d
            uv = uv + (after - before)
        pick = s.pick[i]
        if pick >= 0:
            pick = int(np.flatnonzero(perm == pick)[0])
        img = s.rgb[i].astype(np.float32) / 255.0
        g = 1.0 + r.uniform(-self.gain, self.gain)
        tint = 1.0 + r.uniform(-self.tint, self.tint, size=3)
        img = img * g * tint + r.uniform(-self.offset, self.offset)
        img = img + r.normal(0.0, self.noise, size=img.shape)
        img = np.clip(img, 0.0, 1.0).astype(np.float32)
        return img, kp.astype(np.float32), uv.astype(np.float32), pick


def plain(s: CompactSet, i: int):
    return s.rgb[i].astype(np.float32) / 255.0, s.keypoints[i].astype(np.float32), s.keypoint_uv[i].astype(np.float32), int(s.pick[i])
