"""`compose` makes a relative `cache_root` absolute against the working directory it runs in: plans, manifests,
the history (read by `gc` and `status` from another folder) and the worker processes all use cfg.cache_root, and a
relative one would name another folder as soon as the working directory differs."""

from __future__ import annotations

import engine_toy

from pipeline.config import compose


def test_a_relative_cache_root_is_made_absolute_at_compose_time(tmp_path, monkeypatch):
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=1)
    cfg_dir = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", stages=("count",))
    monkeypatch.chdir(tmp_path)
    cfg = compose(cfg_dir, ["cache_root=rel/cache"])
    assert cfg.cache_root.is_absolute()
    assert cfg.cache_root == (tmp_path / "rel" / "cache").resolve()


def test_a_misspelt_mix_gets_the_closest_name():
    import pytest

    from endo3r.paths import configs_dir

    with pytest.raises(ValueError, match=r"hybird\.yaml does not exist \(did you mean 'hybrid'\?\); available: \["):
        compose(configs_dir(), ["mix=hybird"])
