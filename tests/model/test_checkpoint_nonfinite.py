"""A checkpoint whose weights hold NaN or inf is refused where it is loaded for a run and where it is exported: such
a network ran with exit status 0, every camera fit failing, and re-exported as if it were a working one."""

import pytest
import torch

from endo3r.export.checkpoint import export_weights
from endo3r.model.checkpoint import MODEL_CONFIG_KEY, nonfinite_tensors
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R
from endo3r.options import ReconstructorOptions, load_network


@pytest.fixture(scope="module")
def nan_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    weights = Endo3R(load_model_config("tiny")).state_dict()
    names = [k for k, v in weights.items() if v.is_floating_point()]
    weights[names[2]] = weights[names[2]].clone().fill_(float("nan"))
    weights[names[5]] = weights[names[5]].clone().fill_(float("inf"))
    path = tmp_path_factory.mktemp("ck") / "nan.pth"
    torch.save({"model": weights, MODEL_CONFIG_KEY: load_model_config("tiny").to_dict()}, path)
    return path, [names[2], names[5]]


def test_load_network_refuses_non_finite_weights_naming_the_file_and_tensors(nan_ckpt):
    path, bad = nan_ckpt
    with pytest.raises(ValueError, match=r"nan\.pth: 2 of its \d+ weight tensors hold NaN or inf") as err:
        load_network(ReconstructorOptions(ckpt=str(path)), "test")
    assert f"{bad[0]}, {bad[1]}" in str(err.value)


def test_export_refuses_non_finite_weights(nan_ckpt, tmp_path):
    path, bad = nan_ckpt
    with pytest.raises(ValueError, match=rf"nan\.pth: 2 of .*{bad[0]}"):
        export_weights(path, tmp_path / "out.pth")
    assert not (tmp_path / "out.pth").exists()


def test_a_random_init_model_is_finite():
    # the check reads every tensor of the file: a model whose own buffers held inf would fail every checkpoint
    torch.manual_seed(0)
    assert not [k for k, v in Endo3R(load_model_config("tiny")).state_dict().items() if not torch.isfinite(v).all()]


def test_finite_tensors_whose_sum_overflows_are_not_flagged():
    tensors = {
        "big": torch.full((4,), 3e38),  # finite, sums to inf in float32
        "half": torch.full((8,), 6e4, dtype=torch.float16),  # the same in float16
        "nan": torch.tensor([1.0, float("nan")]),
        "minus_inf": torch.tensor([-float("inf"), 1.0]),
        "both_infs": torch.tensor([float("inf"), -float("inf")]),
        "ints": torch.tensor([1, 2]),
    }
    assert nonfinite_tensors(tensors) == ["nan", "minus_inf", "both_infs"]
