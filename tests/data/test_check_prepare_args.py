"""`make check-data` takes the same ARGS as `make prepare-data` (prepare overrides composed into the real prepare
config), and its `next:` line is a command that plans: for a generated root rendered with other settings than the
config asks for, it carries the overrides that match the rendered sequences."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from endo3r.data.check import PREPARE_RUN_FLAGS, main, split_arguments
from pipeline.cli import main as pipeline_main
from stages import GenerateConfig, generate_synthetic
from tests._hints import prepare_words

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"
G = "datasets.synthetic.source.generate."
MATCHING = [f"{G}frames=3", f"{G}width=48", f"{G}height=32"]  # what the root below was rendered with


@pytest.fixture(scope="module")
def debug_root(tmp_path_factory) -> Path:
    """A synthetic root rendered with debug settings (2 sequences of 3 frames at 48x32), not the yaml's 48 x 320x256."""
    root = tmp_path_factory.mktemp("raw") / "synthetic_debug"
    generate_synthetic(root, GenerateConfig(sequences=2, frames=3, width=48, height=32), progress=False)
    return root


def _next_line(out: str) -> str:
    (line,) = [ln for ln in out.splitlines() if ln.startswith("next: ")]
    return line.removeprefix("next: ")


def _dry_run_plans(command: str, cache: Path, capsys) -> None:
    """The printed command, as a dry run into `cache`, plans every stage (exit 0, nothing failed)."""
    mix, args = prepare_words(command)
    code = pipeline_main(
        ["prepare", "--configs-dir", str(CONFIGS), f"mix={mix}", f"cache_root={cache}", *args, "--dry-run"]
    )
    out = capsys.readouterr().out
    assert code == 0 and "FAILED" not in out, out


def test_dataset_root_form_gets_the_overrides_of_the_rendered_settings(debug_root, tmp_path, capsys):
    assert main(["mix=synthetic", "dataset=synthetic", f"root={debug_root}"]) == 0
    out = capsys.readouterr().out
    assert f"{debug_root} was rendered with " in out and "the command below passes the overrides" in out
    command = _next_line(out)
    mix, args = prepare_words(command)
    assert mix == "synthetic"
    assert args == ["--datasets", "synthetic", f"datasets.synthetic.source.root={debug_root}", *MATCHING]
    _dry_run_plans(command, tmp_path / "cache", capsys)


def test_without_the_matching_overrides_prepare_would_refuse_the_root(debug_root, tmp_path, capsys):
    # the ground truth the `next:` line is checked against: the walkthrough's command fails to plan
    code = pipeline_main(
        [
            "prepare",
            "--configs-dir",
            str(CONFIGS),
            "mix=synthetic",
            f"cache_root={tmp_path / 'cache'}",
            f"datasets.synthetic.source.root={debug_root}",
            "--dry-run",
        ]
    )
    assert code == 1 and "cannot be planned" in capsys.readouterr().out


def test_prepare_overrides_are_accepted_and_carried_to_the_next_line(debug_root, tmp_path, capsys):
    given = [f"datasets.synthetic.source.root={debug_root}", *MATCHING, "stages.pack.params.clip_len=2"]
    assert main(["mix=synthetic", *given, "--datasets", "synthetic"]) == 0
    out = capsys.readouterr().out
    assert "2 of 2 sequences ok" in out and "was rendered with" not in out  # the overrides match: no note
    command = _next_line(out)
    assert prepare_words(command) == ("synthetic", ["--datasets", "synthetic", *given])
    _dry_run_plans(command, tmp_path / "cache", capsys)


def test_skipped_run_flags_come_back_in_the_next_line(debug_root, tmp_path, capsys):
    given = [f"datasets.synthetic.source.root={debug_root}", *MATCHING]
    assert main(["mix=synthetic", *given, "--only", "rectify", "--strict-code"]) == 0
    command = _next_line(capsys.readouterr().out)
    assert prepare_words(command) == ("synthetic", [*given, "--only", "rectify", "--strict-code"])
    _dry_run_plans(command, tmp_path / "cache", capsys)


def test_a_conflicting_generate_override_is_replaced_by_the_matching_one(debug_root, capsys):
    assert main(["mix=synthetic", f"datasets.synthetic.source.root={debug_root}", f"{G}frames=5"]) == 0
    args = prepare_words(_next_line(capsys.readouterr().out))[1]
    assert f"{G}frames=5" not in args and args == [f"datasets.synthetic.source.root={debug_root}", *MATCHING]


def test_a_root_no_override_reproduces_prints_no_next_command(debug_root, capsys):
    # the root is clean; a realism setting cannot be removed by an override, so only deleting the root helps
    argv = ["mix=synthetic", f"datasets.synthetic.source.root={debug_root}", *MATCHING, f"{G}realism.fov_radius=0.9"]
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "no override reproduces the rendered settings" in out and f"delete {debug_root}" in out
    assert "next:" not in out


def test_a_prepare_override_for_a_dataset_the_mix_lacks_is_refused_naming_it(debug_root):
    with pytest.raises(ValueError, match=r"datasets.scared: not in mix 'synthetic'"):
        main(["mix=synthetic", f"datasets.scared.source.root={debug_root}"])


def test_a_generated_root_without_a_record_is_read_off_its_clips(debug_root, tmp_path, capsys):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(debug_root, old)
    (old / "generate.json").unlink()  # as a root rendered before the record existed
    assert main(["mix=synthetic", f"datasets.synthetic.source.root={old}"]) == 0
    args = prepare_words(_next_line(capsys.readouterr().out))[1]
    assert args == [f"datasets.synthetic.source.root={old}", *MATCHING]
    assert json.loads((debug_root / "generate.json").read_text())["frames"] == 3  # nothing written by the check
    assert not (old / "generate.json").exists()


def test_split_arguments():
    argv = ["mix=m", "frames=all", "datasets=[a]", "datasets.a.source.root=/x", "cache_root=c", "--datasets", "a,b"]
    assert split_arguments(argv) == (
        ["mix=m", "frames=all", "datasets=[a]"],
        ["datasets.a.source.root=/x", "cache_root=c"],
        ["a", "b"],
        [],
    )
    assert split_arguments(["framez=all"])[0] == ["framez=all"]  # left to the option parser, which names it
    with pytest.raises(ValueError, match="--datasets takes"):
        split_arguments(["--datasets"])


def test_prepare_run_flags_are_skipped_and_configs_dir_is_the_checks(caplog):
    argv = ["--only", "optical_flow", "mix=m", "--workers=4", "--force", "--configs-dir", "cfg", "--shard", "0/2"]
    with caplog.at_level("WARNING", logger="endo3r.data.check"):
        flags = ["--only", "optical_flow", "--workers=4", "--force", "--shard", "0/2"]
        assert split_arguments(argv) == (["mix=m", "configs_dir=cfg"], [], None, flags)
    assert "ignored prepare run flag(s) --only optical_flow --workers=4 --force --shard 0/2" in caplog.text
    assert split_arguments(["--configs-dir=x", "--datasets=a"]) == (["configs_dir=x"], [], ["a"], [])


def test_the_run_flags_table_matches_the_prepare_parser():
    from pipeline.cli import _parser

    flags = {}
    for action in _parser("prepare")._actions:  # a test may read argparse's action list; the product does not
        for option in action.option_strings:
            if option not in ("-h", "--help", "--datasets", "--configs-dir"):
                flags[option] = action.nargs != 0
    assert flags == PREPARE_RUN_FLAGS


def test_an_excluded_broken_sequence_is_not_checked_and_a_misspelt_exclusion_prints_no_next(
    debug_root, tmp_path, capsys
):
    root = tmp_path / "synthetic_broken"
    generate_synthetic(root, GenerateConfig(sequences=2, frames=3, width=48, height=32), progress=False)
    (root / "sequence_0001.npz").write_bytes(b"not an npz")
    base = ["mix=synthetic", f"datasets.synthetic.source.root={root}", *MATCHING]
    assert main(base) == 1  # the broken sequence is checked and fails
    capsys.readouterr()
    assert main([*base, "datasets.synthetic.exclude=[sequence_0001]"]) == 0
    out = capsys.readouterr().out
    assert "sequence_0001" in out and "excluded, not checked" in out and "1 of 1 sequences ok" in out, out
    # an id the source does not list: prepare refuses it, so no next command is printed
    main([*base, "datasets.synthetic.exclude=[sequence_001]"])
    out = capsys.readouterr().out
    assert not any(ln.startswith("next: ") for ln in out.splitlines()) and "closest listed: sequence_0001" in out, out


def test_the_exclude_hint_quotes_ids_omegaconf_would_read_as_numbers():
    from omegaconf import OmegaConf

    from pipeline.runner import _flow_list

    ids = ["1e3", "007", "a b", "seq_1", "1.5", "true"]
    line = _flow_list(ids)
    assert OmegaConf.to_container(OmegaConf.from_dotlist([f"x={line}"]))["x"] == ids, line
