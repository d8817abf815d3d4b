"""The README is the front door: every make target, module, file and folder it names must exist, and every default
and measured number it quotes must be what its config, dataclass or bench/results/*.json says today."""

import importlib.util
import json
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
TARGETS = set(re.findall(r"^([a-zA-Z_-]+):", (REPO / "Makefile").read_text(), flags=re.M))


def test_every_make_target_it_names_exists():
    # commands, in code spans and blocks: `make <target> ...`
    named = set(re.findall(r"`make ([a-z][a-z-]*)", README)) | set(re.findall(r"^\s*make ([a-z][a-z-]*)", README, re.M))
    assert named, "the README names no make target"
    assert sorted(named - TARGETS) == []


def test_every_module_it_runs_exists():
    modules = set(re.findall(r"python -m ([A-Za-z_][A-Za-z0-9_.]*[A-Za-z0-9_])", README))
    assert "endo3r.training.train" in modules
    missing = [m for m in sorted(modules) if importlib.util.find_spec(m) is None]
    assert missing == []


def test_every_file_and_folder_it_names_exists():
    paths = set(re.findall(r"\b((?:configs|endo3r|tests|stages|pipeline|bench)/[A-Za-z0-9_./-]*)", README))
    concrete = {p.rstrip(".") for p in paths if "<" not in p}
    assert len(concrete) > 20
    missing = sorted(p for p in concrete if not (REPO / p).exists())
    assert missing == []


# ---- the README's numbers and defaults against what produces them -------------------------------------------------
# Each claim is parsed out of the README text (whitespace-normalised, so line wrapping does not matter) and compared
# with its source: a dataclass or config default, or the bench/results/*.json the sentence quotes. A number agrees
# when the source rounds to it at the README's own precision ("0.04" for 0.038, "26" for 26.23). A rewording that
# drops a phrase fails with the phrase: update the pattern here together with the sentence.

TEXT = " ".join(README.split())
RESULTS = REPO / "bench" / "results"


def _claim(pattern: str) -> tuple[str, ...]:
    """The groups of the README's single match of `pattern` (regex on the whitespace-normalised text)."""
    found = re.findall(pattern, TEXT)
    assert len(found) == 1, f"README: expected exactly one match of {pattern!r}, found {len(found)}"
    return found[0] if isinstance(found[0], tuple) else (found[0],)


def _agrees(text: str, value: float) -> bool:
    """`value` rounds to the README number `text` at the precision `text` is written with ("1,000" = 1000)."""
    text = text.replace(",", "")
    decimals = len(text.split(".")[1]) if "." in text else 0
    return abs(float(value) - float(text)) <= 0.5 * 10.0**-decimals + 1e-9


def _check(pairs: list[tuple[str, float]], where: str) -> None:
    """Assert every (README number, source value) pair agrees; the message lists those that do not."""
    wrong = [f"README {t} vs {v:.6g}" for t, v in pairs if not _agrees(t, v)]
    assert wrong == [], f"{where}: {wrong}"


def _bench(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


def test_agrees_rounds_at_the_written_precision():
    assert _agrees("0.04", 0.038) and _agrees("26", 26.23) and _agrees("1,000", 1000) and _agrees("0.080", 0.0799)
    assert not _agrees("0.73", 0.7246) and not _agrees("0.040", 0.0385) and not _agrees("14", 13.3)


def test_demo_defaults_weights_and_training_seeds():
    from omegaconf import OmegaConf

    from endo3r.demo import DemoConfig, demo_weights_path

    seed, frames = _claim(r"\(seed (\d+), (\d+) frames\)")
    assert (int(seed), int(frames)) == (DemoConfig.seed, DemoConfig.frames)
    (mb,) = _claim(r"`endo3r/assets/demo_tiny\.pth` \(([\d.]+) MB\)")
    _check([(mb, demo_weights_path().stat().st_size / 2**20)], "demo weights size (MB of 2^20 bytes)")
    (last_seed,) = _claim(r"synthetic seeds 0-(\d+) ")
    overrides = OmegaConf.load(REPO / "configs" / "train" / "demo.yaml").data.prepare_overrides
    sequences = [
        int(o.split("=")[1]) for o in overrides if o.startswith("datasets.synthetic.source.generate.sequences=")
    ]
    assert sequences == [int(last_seed) + 1]  # the generator renders seeds 0 .. sequences-1


def test_demo_summary_numbers_are_the_recorded_run_of_the_demo_clip():
    from endo3r.demo import DemoConfig

    rec = _bench("selfsup_demo")
    assert rec["eval"]["frames"] == DemoConfig.frames and DemoConfig.seed in rec["eval"]["seeds"]
    shipped = rec["runs"]["shipped"]["per_seed"][str(DemoConfig.seed)]  # the shipped weights on the demo's clip
    abs_rel, delta1 = _claim(r"AbsRel about ([\d.]+) and delta < 1\.25 about ([\d.]+)")
    ate, static = _claim(r"ATE \(about ([\d.]+) mm, against ([\d.]+) mm")
    _check(
        [(abs_rel, shipped["abs_rel"]), (delta1, shipped["delta1"]), (ate, shipped["ate_rmse_mm"]),
         (static, shipped["ate_static_mm"])],
        "make demo summary vs bench/results/selfsup_demo.json runs.shipped",
    )  # fmt: skip


def test_sgbm_defaults_and_their_measured_effect():
    from endo3r.backends.stereo_depth import SGBMParams

    block, clahe, noise = _claim(
        r"\(block (\d+), CLAHE ([\d.]+), a Gaussian pre-filter on views whose estimated noise is at least ([\d.]+) "
        r"grey levels\)"
    )
    p = SGBMParams()
    assert (int(block), float(clahe), float(noise)) == (p.block_size, p.clahe_clip, p.denoise_min_noise_dn)
    n_cov0, n_cov1, n_rel0, n_rel1, q, j_cov0, j_cov1, j_rel0, j_rel1, c_rel0, c_rel1 = _claim(
        r"under sensor noise coverage ([\d.]+) -> ([\d.]+) and AbsRel ([\d.]+) -> ([\d.]+), under JPEG q(\d+) "
        r"([\d.]+) -> ([\d.]+) and ([\d.]+) -> ([\d.]+), clean AbsRel ([\d.]+) -> ([\d.]+)"
    )
    rec = _bench("realism")
    assert rec["settings"]["jpeg"]["effect"]["jpeg_quality"] == int(q)
    before, after = rec["sgbm_candidates"]["previous"], rec["sgbm_candidates"]["default"]
    assert after["params"] == {}  # "default" is SGBMParams() as it stands
    _check(
        [(n_cov0, before["noise"]["sgbm_coverage"]), (n_cov1, after["noise"]["sgbm_coverage"]),
         (n_rel0, before["noise"]["sgbm_absrel"]), (n_rel1, after["noise"]["sgbm_absrel"]),
         (j_cov0, before["jpeg"]["sgbm_coverage"]), (j_cov1, after["jpeg"]["sgbm_coverage"]),
         (j_rel0, before["jpeg"]["sgbm_absrel"]), (j_rel1, after["jpeg"]["sgbm_absrel"]),
         (c_rel0, before["clean"]["sgbm_absrel"]), (c_rel1, after["clean"]["sgbm_absrel"])],
        "SGBM defaults vs bench/results/realism.json sgbm_candidates",
    )  # fmt: skip


def test_stage_and_prepare_defaults():
    from dataclasses import fields

    from omegaconf import OmegaConf

    from endo3r.backends.optical_flow import DISParams
    from stages.rectify import Params as RectifyParams

    w, h = _claim(r"\| `rectify` \| frames at (\d+)x(\d+),")
    assert (int(w), int(h)) == (RectifyParams.width, RectifyParams.height)
    (names,) = _claim(r"`stages\.rectify\.params\.\{([a-z_, ]+)\}`")
    assert set(names.split(", ")) <= {f.name for f in fields(RectifyParams)}
    stages = REPO / "configs" / "stages"
    defaults = [OmegaConf.load(stages / f"{s}.yaml").params.backend for s in ("stereo_depth", "optical_flow")]
    assert re.findall(r"`(\w+)` \(default\)", TEXT) == defaults  # the stage table's rows, in that order
    _claim(r"`strict_code: true` in `configs/prepare\.yaml`.*?it is off by default")
    assert OmegaConf.load(REPO / "configs" / "prepare.yaml").strict_code is False
    old, _new = _claim(r"`stale \(dis\.fb_beta: ([\d.]+) -> ([\d.]+)\)`")
    assert float(old) == DISParams.fb_beta  # the example starts from the default


def test_training_defaults():
    from dataclasses import fields

    from omegaconf import OmegaConf

    from endo3r.losses.camera_fit import CameraFit
    from endo3r.losses.criterion import LossOptions

    train = REPO / "configs" / "train"
    default = OmegaConf.load(train / "default.yaml")
    p_default, p_recipes, recipes = _claim(
        r"`data\.reverse_prob` \(([\d.]+) in `configs/train/default\.yaml`, ([\d.]+) in the ([\w, ]+?) recipes\)"
    )
    assert float(p_default) == default.data.reverse_prob
    for exp in re.split(r", | and ", recipes):
        layer = OmegaConf.load(train / f"{exp}.yaml")  # an exp overlay wins over default.yaml key by key
        assert OmegaConf.select(layer, "data.reverse_prob", default=default.data.reverse_prob) == float(p_recipes), exp
    _claim(r"`loss\.options\.calibrated_K`, on by default")
    _claim(r"`loss\.options\.conf_both_branches=false`: the reference branch only")
    assert LossOptions().calibrated_K is True and LossOptions().conf_both_branches is True
    (knobs,) = _claim(r"`loss\.options\.flow_camera` / `depth_camera`: ([`\w, ]+)\)")
    assert {k.strip("` ") for k in knobs.split(",")} == {f.name for f in fields(CameraFit)}


def test_performance_numbers_match_bench_results():
    # ratios of one run: absolute CPU times do not carry over to another machine, so the README quotes none
    units, engine_pct = _claim(r"A cached rerun of ([\d,]+) units costs the engine (\d+)% of the first run")
    eng = _bench("engine")
    assert int(units.replace(",", "")) == eng["units"]
    cache = _bench("prepare_cache")
    prep = _bench("prepare")["after"]
    sgbm, dis, rect, pool = _claim(
        r"SGBM takes (\d+)% of rectify \+ SGBM \+ DIS, DIS forward \+ backward (\d+)%, rectify (\d+)%, each timed "
        r"alone, and the stages' "
        r"2-thread pool runs them ([\d.]+)x faster than one core"
    )
    # shares of the three stages timed alone (their sum, not the combined pass timed separately, so they add to 100)
    frame_ms = sum(1000 / prep[k] for k in ("sgbm_cpu_fps", "dis_pair_cpu_fps", "rectify_cpu_fps"))
    frames, last, ratio, early0, early1 = _claim(
        r"over a (\d+)-frame stream of the tiny model the mean CPU time per frame of the last (\d+) frames is "
        r"([\d.]+)x that of frames (\d+)-(\d+)"
    )
    (wall_ratio,) = _claim(r"the wall clock of the same run, on the shared machine, gives ([\d.]+)x\)")
    tiny = next(r for r in _bench("stream")["results"] if r["name"] == "tiny_80x64_endo3r_flow-dis")
    assert int(frames) == tiny["frames"] and tiny["late_window"] == [tiny["frames"] - int(last), tiny["frames"]]
    assert tiny["early_window"] == [int(early0), int(early1)] and tiny["memory_flat"] is True
    assert tiny["latency_ok_on"] == "cpu" and tiny["latency_ok"] is True  # "bench/stream.py judges the CPU time"
    fw, fh, net_pct = _claim(r"for the full model at (\d+)x(\d+) the network is (\d+)% of a frame's time")
    full_rec = _bench("stream_full_cpu")
    full = full_rec["results"][0]
    assert f"_{fw}x{fh}_" in full["name"]
    full_frames, full_threads = _claim(r"`stream_full_cpu\.json`: (\d+) frames with (\d+) threads")
    assert (full["frames"], full_rec["threads"]) == (int(full_frames), int(full_threads))
    l0, l1, full_ratio, e0, e1 = _claim(
        r"frames (\d+)-(\d+) take ([\d.]+)x the CPU time of frames (\d+)-(\d+) and memory stays flat"
    )
    assert full["late_window"] == [int(l0), int(l1)] and full["early_window"] == [int(e0), int(e1)]
    assert full["memory_flat"] is True and full["latency_ok_on"] == "cpu"
    loader = {r["workers"]: r for r in _bench("loader")["runs"]}
    faster, workers, main_pct = _claim(
        r"delivers ([\d.]+)x the clips per second with (\d+) `data\.num_workers` than in the main process alone, "
        r"which then spends (\d+)% of the per-clip CPU time"
    )
    w = int(workers)
    _check(
        [(engine_pct, 100 * eng["cached_rerun_s"] / eng["first_run_s"]),
         (_claim(r"a cached `make prepare-data` rerun (\d+)%")[0],
          100 * cache["cached_rerun_s"] / cache["first_run_s"]),
         (_claim(r"of which (\d+)% is the interpreter's start-up and imports")[0],
          100 * cache["startup_import_s"] / cache["first_run_s"]),
         (_claim(r"and (\d+)% the rest \(config, cache checks, summary;")[0],
          100 * cache["beyond_startup_s"] / cache["first_run_s"]),
         (sgbm, 100 * 1000 / prep["sgbm_cpu_fps"] / frame_ms), (dis, 100 * 1000 / prep["dis_pair_cpu_fps"] / frame_ms),
         (rect, 100 * 1000 / prep["rectify_cpu_fps"] / frame_ms),
         (pool, prep["rectify_sgbm_dis_wall_fps_pool"] / prep["rectify_sgbm_dis_wall_fps"]),
         (_claim(r"holds (\d+) KB per frame")[0], prep["cache_bytes_per_frame"]["depth_flow_mask"] / 1000),
         (ratio, tiny["cpu_ratio"]), (wall_ratio, tiny["latency_ratio"]),
         (net_pct, 100 * full["network_mean_s"] / full["mean_s"]), (full_ratio, full["cpu_ratio"]),
         (_claim(r"([\d.]+) MB per clip")[0], loader[0]["mb_per_clip"]),
         (faster, loader[w]["clips_per_s"] / loader[0]["clips_per_s"]),
         (main_pct, 100 * loader[w]["main_cpu_s_per_clip"] / loader[0]["main_cpu_s_per_clip"])],
        "Performance section vs bench/results",
    )  # fmt: skip


def test_stereo_scale_and_selfsup_numbers_match_bench_results():
    s1, s2, s4, x2, x4, big1, big2, cost = _claim(
        r"SGBM AbsRel at 80x64 from 320x256 raw is ([\d.]+) / ([\d.]+) / ([\d.]+) for s = 1 / 2 / 4 "
        r"\(at (\d+)x / (\d+)x the CPU time of s = 1 for s = 2 / 4\), at 320x256 from 640x512 ([\d.]+) -> ([\d.]+) "
        r"for s = 2 at (\d+)x the cost"
    )
    small = _bench("stereo_scale")["cases"]["80x64_from_320x256"]["clean"]
    big = _bench("stereo_scale")["cases"]["320x256_from_640x512"]["clean"]
    sel = _bench("selfsup_demo")
    runs, diag = sel["runs"], sel["diagnostics"]["terms_at"]
    before, after, lr, after_low, lr_low = _claim(
        r"raises depth AbsRel \(([\d.]+) -> ([\d.]+) at lr ([\de.-]+), ([\d.]+) at lr ([\de.-]+)\)"
    )
    from omegaconf import OmegaConf

    assert OmegaConf.load(REPO / "configs" / "train" / "selfsup_demo.yaml").optim.lr == float(lr)
    assert f"optim.lr={lr_low}" in runs["shipped+both_lr1e-5"]["overrides"]
    mse_gt, mse_net, grad_gt, grad_net = _claim(
        r"MSE part is lower than at the network's prediction \(([\d.]+) against ([\d.]+)\) but its gradient-matching "
        r"part is higher \(([\d.]+) against ([\d.]+)\)"
    )
    _check(
        [(s1, small["scale_1"]["abs_rel"]), (s2, small["scale_2"]["abs_rel"]), (s4, small["scale_4"]["abs_rel"]),
         (x2, small["scale_2"]["cpu_ms_per_frame"] / small["scale_1"]["cpu_ms_per_frame"]),
         (x4, small["scale_4"]["cpu_ms_per_frame"] / small["scale_1"]["cpu_ms_per_frame"]),
         (big1, big["scale_1"]["abs_rel"]),
         (big2, big["scale_2"]["abs_rel"]),
         (cost, big["scale_2"]["cpu_ms_per_frame"] / big["scale_1"]["cpu_ms_per_frame"]),
         (_claim(r"best-case affine AbsRel ([\d.]+)\)")[0], sel["diagnostics"]["pseudo_depth_best_affine_abs_rel"]),
         (before, runs["shipped"]["mean"]["abs_rel"]), (after, runs["shipped+both"]["mean"]["abs_rel"]),
         (after_low, runs["shipped+both_lr1e-5"]["mean"]["abs_rel"]),
         (mse_gt, diag["gt"]["depth/mse"]), (mse_net, diag["shipped"]["depth/mse"]),
         (grad_gt, diag["gt"]["depth/grad"]), (grad_net, diag["shipped"]["depth/grad"])],
        "stereo_scale.json / selfsup_demo.json",
    )  # fmt: skip


def test_point_cloud_and_export_numbers_match_bench_results():
    frames, noise, flying, vox_pct, vox, views3_pct, uniform_pct, sample_frames, p99 = _claim(
        r"(\d+)-frame stream with ([\d.]+) mm noise and ([\d.]+)% flying pixels (\d+)% of a ([\d.]+) mm grid's points "
        r"lie beyond 1 mm of the surface \((\d+)% with `ply_min_views=3`\) where the default uniform sample has "
        r"([\d.]+)%; the default sample's cost per frame stays flat at any length \(over (\d+) frames its 99th "
        r"percentile is ([\d.]+)x its median"
    )
    writer = _bench("writer")
    assert f"noise {noise} mm, {flying}% flying pixels" in writer["scene"]
    runs = [r for r in writer["runs"] if r["frames"] == int(frames) and r["max_points"] == 2_000_000]
    uniform = next(r for r in runs if r["voxel"] is None)
    grid = next(r for r in runs if r["voxel"] == float(vox))
    assert int(sample_frames) == int(frames)
    ex_frames, ex_vox, share0, share4, kept = _claim(
        r"`bench/export\.py`'s (\d+)-frame stream at ([\d.]+) mm, points beyond 1 mm of the surface go from "
        r"([\d.]+)% to ([\d.]+)% while ([\d.]+)% of those within 1 mm stay"
    )
    fusion = _bench("export")["fusion"]
    assert (fusion["frames"], fusion["voxel"]) == (int(ex_frames), float(ex_vox))
    by = {(r["min_views"], r["min_neighbors"]): r["cloud"] for r in fusion["runs"]}
    speedup, millions = _claim(r"\((\d+)x faster than pycolmap's one-by-one path on (\d+)M points")
    colmap = next(r for r in _bench("export")["colmap"] if r["format"] == "binary")
    assert colmap["points"] == int(millions) * 1_000_000 and colmap["points3D_identical"] is True
    _check(
        [(vox_pct, 100 * grid["cloud"]["beyond_1mm_share"]),
         (views3_pct, 100 * grid["cloud_min_views_3"]["beyond_1mm_share"]),
         (uniform_pct, 100 * uniform["cloud"]["beyond_1mm_share"]),
         (share0, 100 * by[1, 0]["beyond_1mm_share"]), (share4, 100 * by[1, 4]["beyond_1mm_share"]),
         (kept, 100 * by[1, 4]["within_1mm_points"] / by[1, 0]["within_1mm_points"]),
         (p99, uniform["cloud_ms"]["p99"] / uniform["cloud_ms"]["median"]), (speedup, colmap["speedup"])],
        "writer.json / export.json",
    )  # fmt: skip


def _pooled(variant: dict) -> tuple[float, float, float]:
    """Token shares over all clips of a memory_ablation variant: removed / checked, instrument / removed and
    instrument / checked (the base rate)."""
    a = [s["attribution"] for s in variant["per_seed"].values()]
    removed, checked = sum(x["removed_tokens"] for x in a), sum(x["checked_tokens"] for x in a)
    instrument = sum(x["removed_instrument_tokens"] for x in a)
    base = sum(x["checked_instrument_tokens"] for x in a)
    return removed / checked, instrument / removed, base / checked


def _range(values: list[float], lo: str, hi: str) -> list[tuple[str, float]]:
    return [(lo, min(values)), (hi, max(values))]


def test_memory_ablation_numbers_match_bench_results():
    from endo3r.model.memory_endo3r import Endo3RMemory

    minutes, seed0, seed1, frames, grasper = _claim(
        r"~(\d+) min CPU\): the shipped tiny weights on held-out dynamic synthetic clips \(seeds (\d+)-(\d+), (\d+) "
        r"frames, a grasper on (\d+)% of the pixels"
    )
    rec = _bench("memory_ablation")
    assert rec["seeds"] == list(range(int(seed0), int(seed1) + 1)) and rec["frames"] == int(frames)
    v, clips = rec["variants"], rec["clips"].values()
    assert all(c["frames_instrument_in_view"] == rec["frames"] for c in clips)  # "in every frame"
    e, e_std, released, spann, instr, tissue, ate_lo, ate_hi, static = _claim(
        r"\(AbsRel ([\d.]+) \+- ([\d.]+) `endo3r`, ([\d.]+) `endo3r_released`, ([\d.]+) `spann3r`; instrument "
        r"pixels ([\d.]+) against ([\d.]+) on tissue; ATE ([\d.]+)-([\d.]+) mm, static camera ([\d.]+)\)"
    )
    sd = rec["sampson_diagnostic"].values()
    dis_lo, dis_hi, thresh, gt_lo, gt_hi, adm_lo, adm_hi = _claim(
        r"median Sampson distance ([\d.]+)-([\d.]+) px against the (\d+) px threshold; ([\d.]+)-([\d.]+) px with "
        r"ground-truth flow\) and the key-similarity gate admits (\d+)-(\d+) frames per clip"
    )
    assert float(thresh) == Endo3RMemory.Params().sampson_thresh_px and all(d["thresh_px"] == float(thresh) for d in sd)
    admitted = [s["attribution"]["admitted_frames"] for s in v["endo3r"]["per_seed"].values()]
    assert (min(admitted), max(admitted)) == (int(adm_lo), int(adm_hi))
    n_removed, n_checked, instr_pct, base_pct = _claim(
        r"`mean_3sigma` on d² \(the default\) removes (\d+) of (\d+) tokens per clip, (\d+)% of them instrument "
        r"against a ([\d.]+)% base rate"
    )
    m3 = v["endo3r_mean3sigma"]
    assert m3["params"] == {"sampson_rule": "mean_3sigma"}
    assert m3["mean"]["attribution.checked_tokens"] == int(n_checked)
    removed, instrument, base = _pooled(m3)
    _check(
        [(minutes, rec["wall_s"] / 60), (grasper, 100 * sum(c["dynamic_pixel_frac_mean"] for c in clips) / len(clips)),
         (e, v["endo3r"]["mean"]["depth_all.abs_rel"]), (e_std, v["endo3r"]["std"]["depth_all.abs_rel"]),
         (released, v["endo3r_released"]["mean"]["depth_all.abs_rel"]),
         (spann, v["spann3r"]["mean"]["depth_all.abs_rel"]),
         (instr, v["endo3r"]["mean"]["depth_instrument.abs_rel"]),
         (tissue, v["endo3r"]["mean"]["depth_static.abs_rel"]),
         *_range([x["mean"]["ate_mm"] for x in v.values()], ate_lo, ate_hi),
         (static, sum(c["ate_static_camera_mm"] for c in clips) / len(clips)),
         *_range([d["dis_estimated"]["instrument"]["median_px"] for d in sd], dis_lo, dis_hi),
         *_range([d["gt_gt"]["instrument"]["median_px"] for d in sd], gt_lo, gt_hi),
         (n_removed, m3["mean"]["attribution.removed_tokens"]), (instr_pct, 100 * instrument),
         (base_pct, 100 * base)],
        "memory policies paragraph vs bench/results/memory_ablation.json",
    )  # fmt: skip


def test_memory_ablation_160_numbers_match_bench_results():
    (demo_abs_rel,) = _claim(r"demo AbsRel ([\d.]+), `bench/results/demo160_demo_summary\.json`")
    demo = _bench("demo160_demo_summary")
    assert demo["model"] == "tiny160" and demo["weights"] == "runs/synthetic/demo160/weights.pth"
    removed_pct, instr_pct, base_pct = _claim(
        r"the check fires: it removes ([\d.]+)% of the checked tokens, (\d+)% of them instrument against a (\d+)% base "
        r"rate"
    )
    (per_clip_share,) = _claim(r"the JSON's\s+`removed_instrument_share`, ([\d.]+), is the mean of the per-clip shares")
    rec = _bench("memory_ablation_160")
    assert rec["size_hw"] == [128, 160]
    sd = rec["sampson_diagnostic"].values()
    # "with the true cameras no static token is over the threshold": DIS flow, GT cameras
    assert all(d["dis_gt"]["static"]["frac_over_thresh"] == 0 for d in sd)
    dis_lo, dis_hi, gt_lo, gt_hi = _claim(
        r"median Sampson distance of ([\d.]+)-([\d.]+) px, ground-truth flow ([\d.]+)-([\d.]+) px\)"
    )
    with_check, without, seed0, seed1, with_check2, without2, seed2, seed3 = _claim(
        r"AbsRel is ([\d.]+) with the check and ([\d.]+) without on seeds (\d+)-(\d+), ([\d.]+) against ([\d.]+) on "
        r"seeds (\d+)-(\d+) \(`memory_ablation_160_seeds104-111\.json`\)"
    )
    held_out = _bench("memory_ablation_160_seeds104-111")
    assert rec["seeds"] == list(range(int(seed0), int(seed1) + 1))
    assert held_out["seeds"] == list(range(int(seed2), int(seed3) + 1))
    assert held_out["size_hw"] == rec["size_hw"] and held_out["weights"] == rec["weights"]
    ate_lo, ate_hi = _claim(r"ATE stays at ([\d.]+)-([\d.]+) mm")
    v, v2 = rec["variants"], held_out["variants"]
    removed, instrument, base = _pooled(v["endo3r"])
    _check(
        [(demo_abs_rel, demo["depth_median_scaled"]["abs_rel"]),
         (removed_pct, 100 * removed), (instr_pct, 100 * instrument), (base_pct, 100 * base),
         (per_clip_share, v["endo3r"]["mean"]["attribution.removed_instrument_share"]),
         *_range([d["dis_estimated"]["instrument"]["median_px"] for d in sd], dis_lo, dis_hi),
         *_range([d["gt_gt"]["instrument"]["median_px"] for d in sd], gt_lo, gt_hi),
         (with_check, v["endo3r"]["mean"]["depth_all.abs_rel"]),
         (without, v["endo3r_nocheck"]["mean"]["depth_all.abs_rel"]),
         (with_check2, v2["endo3r"]["mean"]["depth_all.abs_rel"]),
         (without2, v2["endo3r_nocheck"]["mean"]["depth_all.abs_rel"]),
         *_range([x["mean"]["ate_mm"] for x in [*v.values(), *v2.values()]], ate_lo, ate_hi)],
        "160x128 paragraph vs bench/results/memory_ablation_160*.json and demo160_demo_summary.json",
    )  # fmt: skip


def test_evaluation_defaults():
    from endo3r.evaluation.crops import INPUT_CROPS
    from endo3r.evaluation.evaluate import EvalConfig
    from endo3r.evaluation.protocols import PROTOCOLS, get_protocol

    lo, hi, hi_c3vd = _claim(r"on pixels with ([\de.-]+) < GT < (\d+) mm \((\d+) mm on C3VD\)")
    assert PROTOCOLS["per_frame_median"].caps_mm == (float(lo), float(hi))
    assert get_protocol("per_frame_median", "c3vd").caps_mm[1] == float(hi_c3vd)
    w, h = _claim(r"`released` is Endo3R's own protocol \((\d+)x(\d+),")
    assert PROTOCOLS["released"].size_hw == (int(h), int(w))
    assert {int(n) for n in re.findall(r"(\d+)-frame snippet ATE", TEXT)} == {EvalConfig.snippet_length}
    above, c0, c1, rows, r0, r1, cc0, cc1 = map(
        int,
        _claim(
            r"Hamlyn sequences numbered above (\d+) keep columns (\d+):(\d+) of their (\d+)-row frames, C3VD rows "
            r"(\d+):(\d+) and columns (\d+):(\d+)\)"
        ),
    )
    hamlyn, c3vd = INPUT_CROPS["endodac"]["hamlyn"], INPUT_CROPS["endodac"]["c3vd"]
    assert hamlyn.min_sequence_number == above  # "above": a sequence numbered exactly this is not cropped
    assert hamlyn.crop.image_cols == hamlyn.crop.depth_cols == (c0, c1) and hamlyn.crop.exact_height == rows
    assert c3vd.crop.image_rows == c3vd.crop.depth_rows == (r0, r1)
    assert c3vd.crop.image_cols == c3vd.crop.depth_cols == (cc0, cc1)


def test_reconstruct_defaults():
    import inspect

    from endo3r.export.writer import ResultWriter
    from endo3r.model.memory_endo3r import Endo3RMemory
    from endo3r.options import ReconstructorOptions
    from endo3r.reconstruct import ReconstructConfig

    (out,) = _claim(r"default `(outputs/[a-z]+)/`")
    assert out == ReconstructConfig.out
    max_points = inspect.signature(ResultWriter).parameters["max_points"].default
    assert int(_claim(r"at most (\d+) million confident points")[0]) * 1_000_000 == max_points
    # the voxel grid is capped by the same number (ResultWriter passes max_points to VoxelFusion as max_voxels)
    assert int(_claim(r"rather than exceed (\d+)M voxels")[0]) * 1_000_000 == max_points
    _claim(r"`fov=true`, the default")
    assert ReconstructorOptions.fov is True
    (min_frames,) = _claim(r"the default `temporal_frames` >= (\d+)")
    assert Endo3RMemory.Params().temporal_frames >= int(min_frames)
