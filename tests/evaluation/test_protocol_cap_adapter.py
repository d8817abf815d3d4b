"""The per-dataset depth cap (C3VD: 100 mm) is keyed by the ADAPTER that read the frames, as the input crops are,
not by the dataset config's name: a `c3vd_test` config must get C3VD's cap."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from endo3r.data.schema import Frame, Sequence
from endo3r.evaluation.evaluate import FramePrediction, cap_adapter, dataset_adapter, evaluate_sequences
from endo3r.evaluation.rectified import RectifiedSequence

H, W = 8, 10


def _gt() -> np.ndarray:
    """Left half 40 .. 88 mm (scored under any cap), right half 120 mm (scored only under the 150 mm cap)."""
    gt = np.full((H, W), 120.0, np.float32)
    gt[:, : W // 2] = 40.0 + 6.0 * np.arange(H, dtype=np.float32)[:, None]
    return gt


class _MemorySequence(Sequence):
    def __init__(self, dataset: str, n: int = 2):
        super().__init__(dataset=dataset, id="seq1", root=Path("."))
        self.n = n

    def __len__(self) -> int:
        return self.n

    def _iter_frames(self):
        for i in range(self.n):
            yield Frame(index=i, image=np.zeros((H, W, 3), np.uint8), depth_gt=_gt())


class _Oracle:
    """Exact (x 2) where the GT is under 100 mm, badly wrong (30 mm) where it is 120 mm."""

    size_hw = (H, W)
    input_fit = "resize"

    def stream(self, images):
        for _ in images:
            gt = _gt()
            yield FramePrediction(depth=np.where(gt < 100, 2.0 * gt, 30.0), T_wc=np.eye(4))


def _abs_rel(report: dict) -> float:
    return report["overall"]["depth"]["per_frame_median"]["abs_rel"]


def test_adapter_sequences_use_their_own_cap_whatever_the_config_name():
    params = {"input_crop": "none"}  # EndoDAC's C3VD crop needs the raw release's 1350x1080 frames
    for config_name in ("c3vd", "c3vd_test", None):
        report = evaluate_sequences(
            [_MemorySequence("c3vd")], _Oracle(), "per_frame_median", dataset=config_name, protocol_params=params
        )
        assert _abs_rel(report) == pytest.approx(0.0, abs=1e-6)  # the 120 mm pixels are beyond the cap
    # the same frames read by another adapter keep the 150 mm cap, and score the wrong 120 mm pixels
    other = evaluate_sequences([_MemorySequence("hamlyn")], _Oracle(), "per_frame_median", protocol_params=params)
    assert _abs_rel(other) > 0.1


def test_rectified_frames_take_the_config_adapter(tmp_path):
    folder = tmp_path / "c3vd_test" / "rectify" / "k" / "seq1"
    folder.mkdir(parents=True)
    with h5py.File(folder / "rectify.h5", "w") as f:
        f["left"] = np.zeros((2, H, W, 3), np.uint8)
        f["depth_gt"] = np.stack([_gt(), _gt()])
    seq = RectifiedSequence("c3vd_test", "seq1", folder)
    assert cap_adapter(seq, "c3vd") == "c3vd" and cap_adapter(seq, None) == "c3vd_test"
    assert cap_adapter(_MemorySequence("c3vd"), "c3vd_test") == "c3vd"
    report = evaluate_sequences([seq], _Oracle(), "per_frame_median", dataset="c3vd")
    assert _abs_rel(report) == pytest.approx(0.0, abs=1e-6)


def test_dataset_adapter_reads_the_yaml(tmp_path):
    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets" / "c3vd_test.yaml").write_text("name: c3vd_test\nsource:\n  adapter: c3vd\n  root: x\n")
    assert dataset_adapter("c3vd_test", tmp_path) == "c3vd"
    assert dataset_adapter("no_such_config", tmp_path) == "no_such_config"
    assert dataset_adapter("scared_test") == "scared"  # the repository's own configs


def test_read_dataset_yaml_is_read_once_and_passed_on(tmp_path):
    from endo3r.evaluation.evaluate import read_dataset_yaml

    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets" / "c3vd_test.yaml").write_text("name: c3vd_test\nsource:\n  adapter: c3vd\n  root: x\n")
    spec = read_dataset_yaml("c3vd_test", tmp_path)
    assert spec.source.root == "x" and spec.name == "c3vd_test"
    (tmp_path / "datasets" / "c3vd_test.yaml").unlink()  # what was read is used, not the file
    assert dataset_adapter("c3vd_test", tmp_path, dataset_cfg=spec) == "c3vd"
    with pytest.raises(ValueError, match=r"dataset='c3vd_test': no .*c3vd_test\.yaml; known datasets: \[\]"):
        read_dataset_yaml("c3vd_test", tmp_path)
