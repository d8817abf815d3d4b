"""Every `data:` count is checked where the config is built, one message per key: a negative shuffle buffer or
validation count silently meant "none", and three keys shared one message that did not say which was wrong."""

from __future__ import annotations

import pytest

from endo3r.training.data import DataConfig


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("batch_size", 0, "data.batch_size must be an integer >= 1, got 0"),
        ("num_workers", -1, "data.num_workers must be an integer >= 0, got -1"),
        ("shuffle_buffer", -8, "data.shuffle_buffer must be an integer >= 0, got -8"),
        ("val_sequences", -1, "data.val_sequences must be an integer >= 0, got -1"),
        ("val_batches", 1.5, "data.val_batches must be an integer >= 0, got 1.5"),
        ("samples_per_epoch", 1, "data.samples_per_epoch must be an integer >= data.batch_size (2), got 1"),
    ],
)
def test_each_bad_count_names_its_own_key(key, value, message):
    with pytest.raises(ValueError, match="config key " + message.replace("(", r"\(").replace(")", r"\)")):
        DataConfig(**{key: value})


def test_the_defaults_and_zero_counts_pass():
    DataConfig()
    DataConfig(num_workers=0, shuffle_buffer=0, val_sequences=0, val_batches=0, samples_per_epoch=2)
