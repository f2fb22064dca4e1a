"""The policy's properties, on the committed fixture (tests/fixtures/demos) and the tiny model
(models/tiny/): permutation equivariance and ONNX parity (in PyTorch and on the ONNX file), the
export's interface, label-keeping augmentation, a tiny training run whose loss falls, and clear
errors for bad datasets."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from robohitch_training import data as D
from robohitch_training import export as E
from robohitch_training.model import ModelConfig, RoboHitchPolicy, knn_mask
from robohitch_training.train import Experiment, train

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO / "tests/fixtures/demos"
TINY = REPO / "models/tiny"


def tiny_config() -> ModelConfig:
    return Experiment.load(REPO / "training/configs/tiny.toml").model


@pytest.fixture(scope="module")
def fixture_set() -> D.CompactSet:
    return D.load(FIXTURE, image_scale=4, log=lambda *_: None)


@pytest.fixture(scope="module")
def samples():
    return E.samples_from([FIXTURE], 50)


def test_knn_mask_picks_k_nearest_and_is_equivariant():
    torch.manual_seed(0)
    x = torch.randn(2, 20, 3)
    m = knn_mask(x, 3)
    assert (m.sum(-1) == 3).all()
    assert not m.diagonal(dim1=1, dim2=2).any()
    d = torch.cdist(x, x) + torch.eye(20) * 1e9
    want = torch.zeros_like(m)
    want.scatter_(2, d.topk(3, largest=False).indices, True)
    assert torch.equal(m, want)
    perm = torch.randperm(20)
    assert torch.equal(knn_mask(x[:, perm], 3), m[:, perm][:, :, perm])


@pytest.mark.parametrize("variant", ["A", "B", "C", "D"])
def test_shuffling_keypoints_permutes_pick_logits_and_nothing_else(variant, samples):
    torch.manual_seed(1)
    c = tiny_config()
    c.variant = variant
    m = RoboHitchPolicy(c).eval()
    dev = E.permutation_check(lambda r, k, u: E.run_torch(m, r, k, u), samples[:8])
    assert dev <= 1e-4, dev


def test_the_tiny_model_on_disk_matches_pytorch_and_is_equivariant_in_onnx(samples):
    model = E.load_checkpoint(TINY / "robohitch_tiny.pt")
    par = E.parity(model, TINY / "robohitch_tiny.onnx", samples)
    assert par["samples"] == 50
    assert par["argmax_identical"] == 50, par
    assert max(par["max_abs_diff"].values()) <= 1e-4, par
    sess = E.session(TINY / "robohitch_tiny.onnx")
    assert E.permutation_check(lambda r, k, u: E.run_onnx(sess, r, k, u), samples[:10]) <= 1e-4


def test_the_tiny_models_reference_outputs_are_what_onnx_runtime_computes():
    """The files the Rust side's tests read: inputs and the outputs ONNX Runtime gives for them."""
    z = np.load(TINY / "reference.npz")
    sess = E.session(TINY / "robohitch_tiny.onnx")
    out = E.run_onnx(sess, z["rgb"], z["keypoints"], z["keypoint_uv"])
    for name, o in zip(E.OUTPUTS, out):
        np.testing.assert_allclose(o, z[name], atol=1e-5, err_msg=name)


def test_the_export_has_the_interface_and_the_action_space_in_its_metadata(tmp_path):
    c = tiny_config()
    p = E.export(RoboHitchPolicy(c), tmp_path / "m.onnx")
    m = onnx.load(str(p))
    assert m.opset_import[0].version >= 17
    dims = lambda v: [d.dim_value for d in v.type.tensor_type.shape.dim]
    types = {v.name: (v.type.tensor_type.elem_type, dims(v)) for v in list(m.graph.input) + list(m.graph.output)}
    f32, u8 = onnx.TensorProto.FLOAT, onnx.TensorProto.UINT8
    w, h = c.place_cells
    assert types == {
        "rgb": (u8, [1, 480, 640, 3]),
        "keypoints": (f32, [1, 20, 3]),
        "keypoint_uv": (f32, [1, 20, 2]),
        "pick_logits": (f32, [1, 20]),
        "rotation_logits": (f32, [1, c.rotation_bins]),
        "place_logits": (f32, [1, h, w]),
        "done_logit": (f32, [1]),
    }
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["format"] == "robohitch-policy"
    assert (int(meta["rotation_bins"]), int(meta["place_cells_w"]), int(meta["place_cells_h"])) == (c.rotation_bins, w, h)
    assert (float(meta["place_cell_px"]), float(meta["place_origin_u_px"]), float(meta["place_origin_v_px"])) == (c.place_cell_px, *c.place_origin_px)


def test_augmentation_keeps_every_label_right(fixture_set):
    s = fixture_set
    rng = np.random.default_rng(3)
    aug = D.Augment(rng)
    act = np.flatnonzero(s.done == 0)
    for i in act[:10]:
        img, kp, uv, pick = aug(s, i)
        # The relabelled pick is the same keypoint, moved by the jitter only.
        assert np.linalg.norm(kp[pick] - s.keypoints[i][s.pick[i]]) < 0.015
        # Its pixel moved as its position did: projecting the jittered keypoints gives the
        # jittered pixels (up to the perception's own projection of the unjittered ones).
        before = D.project(s.base_from_camera[i], s.intrinsics[i], s.keypoints[i].astype(np.float64))
        resid = s.keypoint_uv[i] - before
        order = [int(np.flatnonzero(np.all(np.isclose(s.keypoints[i], s.keypoints[i][j]), axis=1))[0]) for j in range(20)]
        assert order == list(range(20))
        proj = D.project(s.base_from_camera[i], s.intrinsics[i], kp.astype(np.float64))
        # Match each augmented keypoint to its original by nearest position.
        src = np.array([np.argmin(np.linalg.norm(s.keypoints[i] - k, axis=1)) for k in kp])
        np.testing.assert_allclose(uv, proj + resid[src], atol=1e-3)
        assert img.shape == (120, 160, 3) and 0.0 <= img.min() and img.max() <= 1.0


def test_a_tiny_model_learns_on_the_fixture(tmp_path):
    exp = Experiment.load(REPO / "training/configs/tiny.toml")
    r = train(exp, [FIXTURE], tmp_path, log=lambda *_: None)
    losses = [row["train_total"] for row in r["curves"]]
    assert losses[-1] < 0.8 * losses[0], losses
    assert (tmp_path / "tiny_loss.png").stat().st_size > 1000
    assert (tmp_path / "tiny.pt").is_file()
    assert sorted(r["data"]["train_episodes"]) == [1, 2], "one episode per stratum: both train"


def copy_fixture(tmp_path: Path) -> Path:
    d = tmp_path / "demos"
    shutil.copytree(FIXTURE, d)
    return d


def test_bad_datasets_are_clear_errors_that_name_the_file(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(D.DatasetError, match="no episodes"):
        D.load(empty)
    with pytest.raises(D.DatasetError, match="not a directory"):
        D.load(tmp_path / "nothing")

    d = copy_fixture(tmp_path / "a")
    ep = sorted(d.glob("episode_*/episode.json"))[0]
    ep.write_text("{ not json")
    with pytest.raises(D.DatasetError, match=f"{ep}.*JSON"):
        D.load(d)

    d = copy_fixture(tmp_path / "b")
    step = sorted(d.glob("episode_*/step_001.npz"))[0]
    step.unlink()
    with pytest.raises(D.DatasetError, match=f"{step}: missing"):
        D.load(d)

    d = copy_fixture(tmp_path / "c")
    step = sorted(d.glob("episode_*/step_000.npz"))[0]
    step.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(D.DatasetError, match=f"{step}: unreadable"):
        D.load(d)

    with pytest.raises(D.DatasetError, match="N_r = 13 in the data, 9 wanted"):
        D.load(FIXTURE, rotation_bins=9)

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(D.DatasetError, match=f"{bad}"):
        D.load(bad)


def test_the_compact_copy_round_trips(tmp_path, fixture_set):
    p = tmp_path / "c.npz"
    fixture_set.save(p)
    s = D.load(p)
    assert len(s) == len(fixture_set)
    for k in D.ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(s, k), getattr(fixture_set, k), err_msg=k)


def test_the_split_is_by_episode_and_stratified(fixture_set):
    # Ten episodes, five per stratum: the fixture's two, renumbered five times over.
    parts = []
    for k in range(5):
        p = fixture_set.subset(np.arange(len(fixture_set)))
        p.episode = p.episode + 100 * k
        parts.append(p)
    s = D.CompactSet(action_space=fixture_set.action_space, image_scale=4, **{f: np.concatenate([getattr(p, f) for p in parts]) for f in D.ARRAY_FIELDS})
    tr, va = D.split_by_episode(s, 0.8, 0)
    assert len(np.unique(s.episode[tr])) == 8 and len(np.unique(s.episode[va])) == 2
    assert not set(s.episode[tr]) & set(s.episode[va])
    assert set(s.episode[tr]) | set(s.episode[va]) == set(s.episode)
    for part in (tr, va):
        assert set(s.crossed[part]) == {False, True}, "both strata on both sides"
