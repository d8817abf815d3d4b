"""The copyable `make prepare-data` line in each train config's header makes exactly its `data.prepare_overrides`."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from endo3r.paths import configs_dir
from endo3r.training.train import compose

TRAIN_CONFIGS = configs_dir() / "train"

PREPARE = "# make prepare-data "


def _header_command(name: str) -> str:
    """The header's prepare line of configs/train/<name>.yaml, without its comment marker."""
    lines = [line for line in (TRAIN_CONFIGS / f"{name}.yaml").read_text().splitlines() if line.startswith(PREPARE)]
    assert len(lines) == 1, f"{name}.yaml: expected one '{PREPARE}...' header line, got {len(lines)}"
    return lines[0][2:]


def _make_arguments(command: str, raw: str | None) -> dict[str, str]:
    """The variables `make` receives from `command` as bash expands it (ENDO3R_RAW=raw, or unset)."""
    env = {k: v for k, v in os.environ.items() if k != "ENDO3R_RAW"}
    if raw is not None:
        env["ENDO3R_RAW"] = raw
    # a shell function stands in for make: it prints the words bash hands it, one per line
    out = subprocess.run(
        ["bash", "-c", 'make() { printf "%s\\n" "$@"; }\n' + command],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    words = out.splitlines()
    assert words[0] == "prepare-data", words
    return dict(w.split("=", 1) for w in words[1:])


def _configs_with_overrides() -> list[str]:
    return sorted(p.stem for p in TRAIN_CONFIGS.glob("*.yaml") if compose([f"exp={p.stem}"]).data.prepare_overrides)


def test_the_configs_that_prepare_their_own_shards_are_checked():
    assert {"debug", "demo", "demo160", "selfsup_demo"} <= set(_configs_with_overrides())


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
@pytest.mark.parametrize("name", _configs_with_overrides())
@pytest.mark.parametrize("raw", [None, "/data/endo_raw"])
def test_header_prepare_line_gives_the_configs_overrides(name, raw, monkeypatch):
    if raw is None:
        monkeypatch.delenv("ENDO3R_RAW", raising=False)
    else:
        monkeypatch.setenv("ENDO3R_RAW", raw)
    cfg = compose([f"exp={name}"])
    args = _make_arguments(_header_command(name), raw)
    assert args["MIX"] == cfg.mix
    assert args["ARGS"].split() == cfg.data.prepare_overrides  # make splits $(ARGS) at whitespace
    assert f"{raw or 'data/raw'}/" in args["ARGS"]


@pytest.mark.parametrize(
    "override, message",
    [
        ("loss.weights.smoothness=0.1", r"unknown loss weight\(s\) \['smoothness'\]"),
        ("loss.options.alhpa=0.5", r"alhpa"),
    ],
)
def test_bad_loss_keys_fail_before_the_data_setup(tmp_path, override, message):
    from endo3r.training.train import run

    # no shards under this cache root: a data setup that ran first would fail with the prepare command instead
    cfg = compose(["exp=debug", f"cache_root={tmp_path / 'no_cache'}", f"run_dir={tmp_path / 'run'}", override])
    with pytest.raises(ValueError, match=message):
        run(cfg)
    assert not (tmp_path / "run").exists()


def test_a_missing_init_checkpoint_fails_before_the_data_setup(tmp_path):
    from endo3r.training.train import run

    missing = f"init_ckpt={tmp_path / 'x.pth'}"
    cfg = compose(["exp=debug", f"cache_root={tmp_path / 'no_cache'}", f"run_dir={tmp_path / 'run'}", missing])
    with pytest.raises(FileNotFoundError, match=r"init_ckpt: checkpoint file .*x\.pth not found"):
        run(cfg)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("exp", "offers_null"), [("debug", True), ("finetune_videos", False)])
def test_a_missing_init_checkpoint_says_where_weights_come_from(tmp_path, exp, offers_null):
    # a GT-free recipe (no L_conf) learns nothing from random weights: null is offered only where L_conf trains
    from endo3r.training.train import run

    missing = f"init_ckpt={tmp_path / 'x.pth'}"
    cfg = compose([f"exp={exp}", f"cache_root={tmp_path / 'no_cache'}", f"run_dir={tmp_path / 'run'}", missing])
    with pytest.raises(FileNotFoundError) as err:
        run(cfg)
    assert "Public weights: DUSt3R:" in str(err.value) and "endo3r.pth from the wrld/Endo3R README" in str(err.value)
    assert ("init_ckpt=null" in str(err.value)) == offers_null
