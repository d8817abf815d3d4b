"""Adversarial input to every command: each mistake a user makes is one stderr line with exit status 2 that names the
key, file or value at fault and what was expected, never a traceback and never a silent success."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from endo3r.cli import main
from pipeline.config import config_error_line

REPO = Path(__file__).resolve().parents[1]
DEMO_WEIGHTS = REPO / "endo3r" / "assets" / "demo_tiny.pth"
BAR = re.compile(r"%\||\d+(/\d+)? \[\d+:\d\d")  # a progress line: tqdm's bar (a terminal) or a log's line
TINY = ["random_init=true", "model=tiny", "flow=null"]


def _one_error_line(err: str, prefix: str) -> str:
    """The single stderr line of an input error, checked to start with `prefix` and carry no traceback."""
    lines = [line.rsplit("\r", 1)[-1] for line in err.split("\n")]  # a tqdm bar redraws its line after \r
    lines = [
        line for line in lines if line.strip() and not BAR.search(line) and not line.startswith(("INFO ", "WARNING "))
    ]
    lines = [line for line in lines if not line.startswith(("reconstruct:", "Seed set"))]  # a 0-frame bar, Lightning
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix) and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def frames_dir(tmp_path) -> Path:
    """Three 80x64 RGB frames as PNGs."""
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 255, (64, 80, 3), dtype=np.uint8))
    return folder


def _omegaconf_error(given: dict) -> OmegaConfBaseException:
    """What omegaconf raises when `given` is merged onto a schema with an int, a str and a list field."""
    from dataclasses import field, make_dataclass

    fields = [("frames", int, 24), ("out", str, "x"), ("export", list, field(default_factory=list))]
    schema = make_dataclass("S", fields)
    with pytest.raises(OmegaConfBaseException) as err:
        OmegaConf.merge(OmegaConf.structured(schema), given)
    return err.value


@pytest.mark.parametrize(
    "given, expected",
    [
        ({"frames": "abc"}, "config key frames=abc: Value 'abc' of type 'str' could not be converted to Integer"),
        ({"frames": {"x": 1}}, "config key 'frames' holds one value, not a group: set frames=<value>, not frames."),
        ({"frames": [1, 2]}, "config key frames=[1, 2]: a list where one value is expected"),
        ({"out": None}, "config key 'out' is empty or null; expected a value"),
        ({"export": "colmap"}, "config key export=colmap: expected a list, e.g. export=[colmap]"),
    ],
)
def test_config_error_line_names_key_value_and_expectation(given, expected):
    line = config_error_line(_omegaconf_error(given), given)
    assert "\n" not in line and line.startswith(expected), line


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["demo", "frames=abc"], "config key frames=abc: Value 'abc'"),
        (["demo", "seed.x=1"], "config key 'seed' holds one value, not a group"),
        (["demo", "frames=[1,2]"], "config key frames=[1, 2]: a list where one value is expected"),
        (["demo", "frames="], "config key 'frames' is empty or null"),  # out= is valid: null = per weights
        (["reconstruct", "input=x", "export=colmap"], "export=colmap: expected a list, e.g. export=[colmap]"),
        (["demo", "frames=2"], "frames=2: expected at least 3"),
    ],
)
def test_key_value_type_errors_are_one_line(argv, needle, capsys):
    assert main(argv) == 2
    line = _one_error_line(capsys.readouterr().err, f"endo3r {argv[0]}: error:")
    assert needle in line, line


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["status", "mix=synthetic", "workers=abc"], "config key workers=abc"),
        (["status", "mix=synthetic", "workers.x=1"], "config key 'workers' holds one value, not a group"),
        (["status", "mix="], "config key 'mix' is empty or null"),
    ],
)
def test_prepare_config_type_errors_are_one_line(argv, needle, capsys):
    assert main(argv) == 2
    assert needle in _one_error_line(capsys.readouterr().err, "endo3r status: error: command line:")


def test_train_config_type_errors_are_one_line():
    from endo3r.training.train import compose

    with pytest.raises(ValueError) as err:
        compose(["mix=synthetic", "exp=x", "trainer.max_steps=abc"])
    assert "\n" not in str(err.value) and "config key trainer.max_steps=abc:" in str(err.value)
    with pytest.raises(ValueError, match=r"config key 'data.seed' holds one value, not a group"):
        compose(["mix=synthetic", "exp=x", "data.seed.x=1"])


def test_configs_env_pointing_at_a_file_is_one_line_for_prepare_commands(tmp_path, monkeypatch, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    monkeypatch.setenv("ENDO3R_CONFIGS", str(a_file))
    assert main(["status", "mix=synthetic"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r status: error:")
    assert f"ENDO3R_CONFIGS='{a_file}'" in line and "is a file" in line


def test_raw_root_that_is_a_file_is_a_problem_for_check(tmp_path, monkeypatch, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    monkeypatch.setenv("ENDO3R_RAW", str(a_file))
    assert main(["check", "mix=synthetic"]) == 1  # before: "0 of 0 sequences ok", exit 0
    out = capsys.readouterr().out
    assert f"{a_file} is a file, expected a folder" in out and "1 dataset(s) not readable: synthetic" in out


@pytest.fixture
def bad_checkpoints(tmp_path) -> dict[str, Path]:
    """Files a user passes as ckpt= that are not the model's weights."""
    text = tmp_path / "notes.pth"
    text.write_text("hello, this is not a checkpoint\n")
    folder = tmp_path / "weights_dir"
    folder.mkdir()
    other = tmp_path / "other_net.pth"
    torch.save({"fc.weight": torch.zeros(2, 2), "fc.bias": torch.zeros(2)}, other)
    return {"text": text, "folder": folder, "other": other}


@pytest.mark.parametrize(
    "which, trust, needle",
    [
        ("text", False, "not a readable checkpoint (it starts with b'hello, t': neither a torch.save zip archive"),
        ("text", True, "not a readable checkpoint (it starts with b'hello, t'"),
        ("folder", False, "is a folder, expected a checkpoint file"),
        ("other", False, "none of its tensors is a parameter of the model (e.g. 'fc.weight')"),
    ],
)
def test_a_checkpoint_that_is_not_one_is_one_line(bad_checkpoints, frames_dir, tmp_path, which, trust, needle, capsys):
    path = bad_checkpoints[which]
    argv = ["reconstruct", f"input={frames_dir}", f"ckpt={path}", "model=tiny", f"out={tmp_path / 'out'}"]
    assert main([*argv, f"ckpt_trust={str(trust).lower()}"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    assert str(path) in line and needle in line, line
    assert not (tmp_path / "out").exists()  # before: another network's weights ran as random weights, exit 0


@pytest.mark.parametrize("trust", [False, True])
@pytest.mark.parametrize("legacy", [False, True])
def test_a_truncated_checkpoint_is_a_named_error_wherever_it_was_cut(tmp_path, legacy, trust):
    from endo3r.model.checkpoint import read_checkpoint

    whole = tmp_path / "whole.pth"
    torch.save({"model": {"w": torch.zeros(100)}}, whole, _use_new_zipfile_serialization=not legacy)
    data = whole.read_bytes()
    cut = tmp_path / "cut.pth"
    for n in (1, 2, 10, len(data) // 2, len(data) - 10):  # 1: a legacy pickle's PROTO byte alone (an IndexError)
        cut.write_bytes(data[:n])
        with pytest.raises(ValueError, match=rf"{cut}: not a readable checkpoint"):
            read_checkpoint(cut, trust=trust)


def test_a_safetensors_file_is_read_whatever_its_suffix(tmp_path):
    from safetensors.torch import save_file

    from endo3r.model.checkpoint import read_checkpoint

    sd = {"a.weight": torch.arange(6.0).reshape(2, 3)}
    for name in ("w.safetensors", "w.SAFETENSORS", "w.bin"):
        save_file(sd, str(tmp_path / name))
        ckpt = read_checkpoint(tmp_path / name)
        assert ckpt.args is None and torch.equal(ckpt.state_dict["a.weight"], sd["a.weight"]), name
        assert ckpt.model_config is None


def test_torch_allow_list_refusal_is_one_line(tmp_path):
    from endo3r.model.checkpoint import read_checkpoint

    path = tmp_path / "pickled.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "extra": Path("x")}, path)  # a class outside the allow-list
    with pytest.raises(ValueError) as err:
        read_checkpoint(path)
    assert "\n" not in str(err.value) and "weights-only allow-list" in str(err.value) and "ckpt_trust" in str(err.value)


def test_each_pnp_backend_takes_only_the_keys_it_reads():
    from endo3r.model.cameras import check_pnp_options

    assert check_pnp_options({"backend": "gauss_newton", "stride": 2, "n_iters": 3}) == {
        "backend": "gauss_newton", "stride": 2, "n_iters": 3}  # fmt: skip
    assert check_pnp_options({"backend": "opencv", "max_points": 100, "ransac_iters": 5})["max_points"] == 100
    with pytest.raises(ValueError, match=r"\['max_points'\] are not read by pnp.backend=gauss_newton"):
        check_pnp_options({"backend": "gauss_newton", "max_points": 100})


@pytest.mark.parametrize(
    "option, needle",
    [
        ("device=bogus", "device='bogus': not a torch device; expected cpu, cuda"),
        ("pnp.backend=bogus", "pnp.backend='bogus': expected one of ['pycolmap', 'opencv', 'gauss_newton']"),
        ("pnp.ransac_iter=5", "pnp: key(s) ['ransac_iter'] are not read by pnp.backend=pycolmap; its keys are"),
        ("pnp.n_iters=3", "pnp: key(s) ['n_iters'] are not read by pnp.backend=pycolmap"),  # a Gauss-Newton key
    ],
)
def test_reconstructor_options_fail_before_the_run(frames_dir, tmp_path, option, needle, capsys):
    # before: device=bogus was a torch traceback; pnp.backend=bogus froze every camera with a warning, exit 0
    argv = ["reconstruct", f"input={frames_dir}", *TINY, f"out={tmp_path / 'out'}", option]
    assert main(argv) == 2
    assert needle in _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_cuda_device_without_a_gpu_is_one_line():
    from endo3r.options import check_device

    with pytest.raises(ValueError, match=r"device='cuda:1': torch sees no CUDA GPU on this machine; use device=cpu"):
        check_device("cuda:1")
    assert check_device("cpu") == torch.device("cpu")


def test_check_pnp_options_accepts_every_real_option():
    from endo3r.model.cameras import check_pnp_options

    good = {"backend": "opencv", "ransac_iters": 10, "conf_thresh": 1.0, "max_points": 64, "seed": 1}
    assert check_pnp_options(good) == good and check_pnp_options(None) == {}
    # every pnp option this repository passes: bench scripts, tests, README
    assert check_pnp_options({"backend": "gauss_newton"}) == {"backend": "gauss_newton"}


def test_raft_weights_that_are_not_a_torch_file_are_one_line(bad_checkpoints, tmp_path):
    from endo3r.backends.optical_flow import make_flow_backend

    with pytest.raises(ValueError, match=r"notes.pth' is not a torch.save file \(KeyError"):
        make_flow_backend("raft", model="raft_small", weights=str(bad_checkpoints["text"]))
    listed = tmp_path / "list.pth"
    torch.save([1, 2], listed)
    with pytest.raises(ValueError, match=r"list.pth' holds a list, not a raft_small state_dict"):
        make_flow_backend("raft", model="raft_small", weights=str(listed))
    with pytest.raises(ValueError) as err:
        make_flow_backend("raft", model="raft_small", weights=str(bad_checkpoints["other"]))
    assert "\n" not in str(err.value) and "missing (e.g. [" in str(err.value) and "2 unexpected" in str(err.value)


def test_checkpoint_export_refuses_a_folder_out_and_another_network(bad_checkpoints, tmp_path, capsys):
    prefix = "endo3r checkpoint: error:"  # the command as typed
    out_dir = tmp_path / "exports"
    out_dir.mkdir()
    assert main(["checkpoint", str(DEMO_WEIGHTS), str(out_dir)]) == 2  # before: a torch RuntimeError traceback
    assert f"out {out_dir}: is a folder, expected the path of the .pth file" in _one_error_line(
        capsys.readouterr().err, prefix
    )
    mine = tmp_path / "mine.pth"
    assert main(["checkpoint", str(bad_checkpoints["other"]), str(mine)]) == 2  # before: written, exit 0
    line = _one_error_line(capsys.readouterr().err, prefix)
    assert "none of its 2 tensors is an Endo3R / DUSt3R / Spann3R parameter" in line and not mine.exists()
    assert main(["checkpoint", str(bad_checkpoints["text"]), str(mine)]) == 2  # before: KeyError traceback
    assert "not a readable checkpoint" in _one_error_line(capsys.readouterr().err, prefix)
    assert main(["checkpoint", str(DEMO_WEIGHTS), str(mine)]) == 0 and mine.is_file()  # the real file still exports


def test_eval_of_a_raw_dataset_that_is_not_there_names_the_folder_and_endo3r_raw(tmp_path, monkeypatch, capsys):
    # hamlyn is scored on its raw frames: the adapter's "missing Hamlyn root folder" alone did not say what to set
    monkeypatch.setenv("ENDO3R_RAW", str(tmp_path / "raw"))
    assert main(["eval", "dataset=hamlyn", "random_init=true", "model=tiny"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r eval: error:")
    assert f"{tmp_path / 'raw' / 'hamlyn'}: the raw folder of dataset hamlyn does not exist" in line
    assert f"ENDO3R_RAW = {tmp_path / 'raw'}" in line and "root=<folder>" in line


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("compile=foo", r"compile='foo': expected one of \['default', 'reduce-overhead'"),
        (
            "flow_params.foo=1",
            r"flow_params of the dis flow backend: unknown key\(s\) \['foo'\]; valid keys: \['preset'",
        ),
    ],
)
def test_a_bad_compile_mode_or_flow_param_is_one_line(tmp_path, capsys, arg, message):
    # both reached torch.compile / the params dataclass and ended as a traceback
    import cv2
    import numpy as np

    for i in range(2):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
    assert main(["reconstruct", f"input={tmp_path}", "random_init=true", "model=tiny", arg]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    assert re.search(message, line), line


def test_backend_params_name_unknown_keys_and_compile_static_refuses_a_mode():
    from endo3r.backends.optical_flow import make_flow_backend
    from endo3r.backends.stereo_depth import make_stereo_backend
    from endo3r.model import Endo3R
    from endo3r.model.config import load_model_config

    with pytest.raises(ValueError, match=r"raft flow backend: unknown key\(s\) \['iters'\]; valid keys: \["):
        make_flow_backend("raft", iters=12)
    with pytest.raises(ValueError, match=r"sgbm stereo backend: unknown key\(s\) \['num_disparity'\]"):
        make_stereo_backend("sgbm", num_disparity=64)
    with pytest.raises(ValueError, match=r"compile='fast': expected one of"):
        Endo3R(load_model_config("tiny")).compile_static("fast")


def test_a_port_out_of_range_is_an_argument_error(tmp_path, capsys):
    from endo3r.export.view import main as view

    with pytest.raises(SystemExit) as exit_:
        view([str(tmp_path), "--port", "80000"])
    assert exit_.value.code == 2 and "a TCP port is 0 to 65535, got 80000" in capsys.readouterr().err


def test_a_stride_that_leaves_one_frame_names_it(tmp_path, capsys):
    import cv2
    import numpy as np

    for i in range(5):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), np.full((48, 64, 3), 30 * i, np.uint8))
    args = ["reconstruct", f"input={tmp_path}", "random_init=true", "model=tiny", f"out={tmp_path / 'out'}"]
    assert main([*args, "stride=5"]) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    assert "needs at least 2 frames to reconstruct (stride=5 kept 1 of its 5 frames)" in line


def test_reconstruct_reports_a_missing_input_before_loading_any_checkpoint(tmp_path, capsys):
    # the input is opened first: a wrong path must not wait for (or be hidden behind) a multi-GB checkpoint load
    args = ["reconstruct", f"input={tmp_path / 'no_such.mp4'}", f"ckpt={tmp_path / 'no_such.pth'}"]
    assert main(args) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    assert "no_such.mp4" in line and "no_such.pth" not in line


def test_a_file_in_the_folder_that_is_no_image_is_refused_before_any_frame(tmp_path, capsys):
    # it sorts last: without the up-front check every other frame ran first and the run was then thrown away
    import cv2
    import numpy as np

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "zz_broken.png").write_bytes(b"this is not an image")
    args = ["reconstruct", f"input={tmp_path}", f"ckpt={tmp_path / 'no_such.pth'}", f"out={tmp_path / 'out'}"]
    assert main(args) == 2  # the input is what is reported, before the (missing) checkpoint
    line = _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    assert f"{tmp_path / 'zz_broken.png'}: not a readable image" in line and "no_such.pth" not in line


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_a_truncated_frame_is_refused_before_any_frame_and_names_the_file(tmp_path, capsys, suffix):
    # a copy cut short keeps a valid signature; a JPEG even decodes, its missing rows grey, so it would run silently
    rng = np.random.default_rng(1)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}{suffix}"), rng.integers(0, 255, (64, 80, 3), dtype=np.uint8))
    cut = tmp_path / f"1{suffix}"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size * 2 // 3])
    args = ["reconstruct", f"input={tmp_path}", f"ckpt={tmp_path / 'no_such.pth'}", f"out={tmp_path / 'out'}"]
    assert main(args) == 2
    line = _one_error_line(capsys.readouterr().err, "endo3r reconstruct: error:")
    kind = "PNG" if suffix == ".png" else "JPEG"
    assert f"{cut}: truncated (the {kind} ends before its end-of-image marker" in line and "no_such.pth" not in line


def test_truncation_tells_a_cut_short_image_from_a_complete_one_with_data_appended(tmp_path):
    from endo3r.data._common import truncation
    from endo3r.frames import open_frames

    image = np.random.default_rng(2).integers(0, 255, (64, 80, 3), dtype=np.uint8)
    for suffix in (".png", ".jpg"):
        whole = tmp_path / f"whole{suffix}"
        cv2.imwrite(str(whole), image)
        assert truncation(whole) is None
        # a phone's motion photo appends a video after the JPEG's end marker: far from the file's end, yet complete
        appended = tmp_path / f"appended{suffix}"
        appended.write_bytes(whole.read_bytes() + bytes(range(256)) * 64)
        assert truncation(appended) is None and cv2.imread(str(appended)) is not None
        short = tmp_path / f"short{suffix}"
        short.write_bytes(whole.read_bytes()[:-40])
        assert truncation(short) is not None
    assert truncation(tmp_path / "whole.bmp") is None  # other formats are left to their decoder
    folder = tmp_path / "folder"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.jpg"), image)
    (folder / "1.jpg").write_bytes((tmp_path / "short.jpg").read_bytes())
    frames = iter(open_frames(folder))  # read frame by frame (the Python API): the short JPEG fails at its frame
    assert next(frames).shape == (64, 80, 3)
    with pytest.raises(ValueError, match=re.escape(f"{folder / '1.jpg'} (frame 1): truncated (the JPEG ends")):
        next(frames)
