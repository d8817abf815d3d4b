"""`did_you_mean`, the one suggestion for a misspelt name (an `endo3r` or engine command, a config key, a mix, a
dataset): four copies of it used to build it each in its own way."""

from __future__ import annotations

from pipeline.config import did_you_mean


def test_the_closest_known_name_is_suggested_in_the_sentences_form():
    assert did_you_mean("recnstruct", ["view", "reconstruct", "report"]) == " (did you mean 'reconstruct'?)"
    assert did_you_mean("max_step", {"max_steps": 1, "lr": 2}) == " (did you mean 'max_steps'?)"


def test_a_name_like_none_of_them_gets_no_suggestion():
    assert did_you_mean("zzz", ["reconstruct", "view"]) == ""
    assert did_you_mean("view", []) == ""
