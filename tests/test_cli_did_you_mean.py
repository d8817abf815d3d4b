"""A misspelt command or dataset id gets the closest valid one named (before: only the full list)."""

from __future__ import annotations

from endo3r.cli import main as endo3r
from endo3r.data.check import main as check
from pipeline.cli import main as pipeline


def test_a_misspelt_endo3r_command_names_the_closest_one(capsys):
    assert endo3r(["recnstruct"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("endo3r: unknown command 'recnstruct' (did you mean 'reconstruct'?)\n")
    assert endo3r(["zzz"]) == 2
    assert capsys.readouterr().err.startswith("endo3r: unknown command 'zzz'\n")  # nothing close: no guess


def test_a_misspelt_pipeline_command_names_the_closest_one(capsys):
    assert pipeline(["prepair"]) == 2
    assert capsys.readouterr().err.startswith("unknown command 'prepair' (did you mean 'prepare'?)\nusage: ")


def test_check_of_a_misspelt_dataset_names_the_closest_one(capsys):
    assert check(["dataset=hamlin"]) == 1
    out = capsys.readouterr().out
    assert "dataset='hamlin': no " in out and "hamlin.yaml (did you mean 'hamlyn'?); known datasets: [" in out
