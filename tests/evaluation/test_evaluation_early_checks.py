"""Option mistakes of `make eval` fail before the model loads, naming the option, not at the first sequence; so do
the data's (a misspelt dataset, a missing raw folder or prepared cache), which came after a checkpoint's long read."""

import pytest

from endo3r.evaluation import evaluate
from endo3r.evaluation.protocols import PROTOCOLS, resolve_protocols

ARGS = ["dataset=synthetic", "frame_source=raw", "random_init=true", "model=tiny"]


@pytest.mark.parametrize(
    ("value", "needle"),
    [
        ("1", "max_frames=1: a reconstruction needs at least 2 frames"),
        ("0", "max_frames=0: expected an integer >= 2"),
        ("-1", "max_frames=-1: expected an integer >= 2"),
    ],
)
def test_a_max_frames_below_two_is_refused_before_the_model_loads(no_model, value, needle):
    with pytest.raises(ValueError, match=needle):
        evaluate.main([*ARGS, f"max_frames={value}"])


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["protocol=median"], r"evaluate: protocol='median': unknown depth protocol; expected all or one of"),
        (
            ["protocol_params={max_dpeth: 3}"],
            r"protocol_params=\{'max_dpeth': 3\}: .*unknown field\(s\) \['max_dpeth'\]",
        ),
        (
            ["protocol=all", "protocol_params={min_depth: 500.0}"],
            r"protocol_params=\{'min_depth': 500.0\}: .*min_depth",
        ),
    ],
)
def test_a_bad_protocol_or_protocol_param_is_refused_before_the_model_loads(no_model, extra, needle):
    with pytest.raises(ValueError, match=needle):
        evaluate.main([*ARGS, *extra])


def test_resolve_protocols_names_and_checks_every_protocol():
    assert resolve_protocols("all") == sorted(PROTOCOLS)
    assert resolve_protocols(["released", "per_frame_median"], {"max_depth": 90.0}) == ["released", "per_frame_median"]
    # a value of the wrong type is a bad option too, not a TypeError from inside DepthProtocol
    with pytest.raises(ValueError, match=r"protocol_params=\{'max_depth': 'far'\}"):
        resolve_protocols("released", {"max_depth": "far"})


# ------------------------------------------------------- the data's errors: before the checkpoint is read, too


def test_a_misspelt_dataset_is_refused_before_the_model_loads(no_model):
    with pytest.raises(ValueError, match=r"dataset='hamlin': no .*hamlin\.yaml \(did you mean 'hamlyn'\?\)"):
        evaluate.main(["dataset=hamlin", "random_init=true", "model=tiny"])


def test_a_missing_raw_folder_is_refused_before_the_model_loads(no_model, tmp_path):
    from endo3r.data.schema import DataError

    with pytest.raises(DataError, match=rf"root={tmp_path / 'gone'}: no such folder"):
        evaluate.main(["dataset=hamlyn", f"root={tmp_path / 'gone'}", "random_init=true", "model=tiny"])


def test_a_missing_ckpt_comes_before_the_data(tmp_path, capsys, no_model):
    # the data lookup (a missing raw folder here) is slower than this instant check, which used to wait for it
    argv = ["dataset=hamlyn", "frame_source=raw", f"root={tmp_path / 'nowhere'}", f"out={tmp_path / 'ev'}"]
    assert evaluate.run_cli(evaluate.main, "endo3r.evaluation.evaluate", argv) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "ckpt=<file> is required" in last and "nowhere" not in last
