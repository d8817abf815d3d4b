"""Streaming benchmark: per-frame latency and memory over a long stream (JSON line + bench/results/stream.json).

Default: tiny config, CPU, 500 frames, spann3r policy; checks that the mean latency of the last 100 frames is at
most 1.15x the mean of frames 20-120 and that memory stops growing once the buffers are full.
`--full` adds the full config at 320x256 over `--full-frames` frames (slow on CPU). `--device cuda --bf16` is the GPU
mode used by bench/gpu.sh; `--flow` adds a RAFT (torchvision raft_large, random weights) pass per frame.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from endo3r.model import Endo3R, ModelConfig, build_policy  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_stream(cfg: ModelConfig, n_frames: int, device: str, bf16: bool, flow: bool, policy: str, seed: int = 0):
    torch.manual_seed(seed)
    model = Endo3R(cfg).eval().to(device)
    params = {}
    if policy == "spann3r" and cfg.enc_embed_dim != ModelConfig.full().enc_embed_dim:
        # Keep as many frames in memory as the full model at 320x256 (4000 tokens / 320 per frame = 12.5 frames),
        # so the buffers fill before frame 20 as they would at full size.
        n_tok = (cfg.img_size[0] // cfg.patch_size) * (cfg.img_size[1] // cfg.patch_size)
        params["long_mem_size"] = round(4000 / 320 * n_tok)
    pol = build_policy(policy, params)
    state = model.init_stream(pol)
    h, w = cfg.img_size
    raft = None
    if flow:
        from torchvision.models.optical_flow import raft_large

        raft = raft_large(weights=None).eval().to(device)
    # A smooth moving pattern, so consecutive frames are similar like video (exercises the similarity check).
    v, u = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    lat, rss, tokens, gpu_peak = [], [], [], 0.0
    prev = None
    cuda = device.startswith("cuda")
    with torch.no_grad(), torch.autocast(device_type="cuda" if cuda else "cpu", dtype=torch.bfloat16, enabled=bf16):
        for t in tqdm(range(n_frames), desc=f"stream {cfg.enc_embed_dim}d", unit="frame", leave=False, disable=None):
            img = torch.stack([torch.sin((u + 3 * t) / 7.0 + c) * torch.cos((v - 2 * t) / 9.0) for c in range(3)])[None]
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model.stream_step(state, img)
            if raft is not None and prev is not None:
                raft(prev, img, num_flow_updates=20)
            if cuda:
                torch.cuda.synchronize()
            lat.append(time.perf_counter() - t0)
            prev = img
            rss.append(_rss_mib())
            tokens.append(pol.num_tokens)
    if cuda:
        gpu_peak = torch.cuda.max_memory_allocated() / 2**20
    return lat, rss, tokens, gpu_peak, pol.capacity


def summarise(name, lat, rss, tokens, gpu_peak, capacity, n_frames) -> dict:
    out = {
        "name": name,
        "frames": n_frames,
        "mean_s": sum(lat[1:]) / max(len(lat) - 1, 1),
        "fps": (len(lat) - 1) / max(sum(lat[1:]), 1e-9),
        "max_tokens": max(tokens),
        "capacity": capacity,
    }
    if n_frames >= 220:
        early = sum(lat[20:120]) / 100
        late = sum(lat[-100:]) / 100
        out.update(
            mean_20_120_s=early,
            mean_last100_s=late,
            latency_ratio=late / early,
            latency_ok=late <= 1.15 * early,
            rss_mib_at_120=rss[119],
            rss_mib_end=rss[-1],
            rss_growth_mib=rss[-1] - rss[119],
            memory_flat=rss[-1] - rss[119] < 50,
        )
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if gpu_peak:
        out["peak_gpu_mib"] = gpu_peak
    return out


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=500, help="tiny-config stream length")
    p.add_argument("--full", action="store_true", help="also the full config at 320x256 (slow on CPU)")
    p.add_argument("--full-only", action="store_true", help="only the full config")
    p.add_argument("--full-frames", type=int, default=5, help="frames of the full-config stream")
    p.add_argument("--device", default="cpu")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (heads stay fp32)")
    p.add_argument("--flow", action="store_true", help="add one RAFT pass per frame")
    p.add_argument("--policy", default="spann3r")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(RESULTS / "stream.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    results = []
    if not a.full_only:
        r = run_stream(ModelConfig.tiny(), a.frames, a.device, a.bf16, a.flow, a.policy)
        results.append(summarise("tiny_64x80", *r, a.frames))
    if a.full or a.full_only:
        r = run_stream(ModelConfig.full(), a.full_frames, a.device, a.bf16, a.flow, a.policy)
        results.append(
            summarise(f"full_320x256{'_bf16' if a.bf16 else ''}{'_flow' if a.flow else ''}", *r, a.full_frames)
        )
    meta = {"device": a.device, "torch": torch.__version__, "threads": a.threads, "policy": a.policy}
    if a.device.startswith("cuda"):
        meta["gpu"] = torch.cuda.get_device_name()
    record = {"bench": "stream", **meta, "results": results}
    print(json.dumps(record))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(a.out + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, a.out)
    return results


if __name__ == "__main__":
    main()
