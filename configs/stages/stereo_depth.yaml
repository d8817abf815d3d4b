# Stage `stereo_depth` (stages/stereo_depth.py): metric depth (mm) of the rectified left view.
params:
  backend: sgbm     # sgbm (OpenCV, no weights) | torchscript (a learned stereo net: torch.export .pt2 or torch.jit.save)
  sgbm: {}          # endo3r.backends.stereo_depth.SGBMParams: num_disparities, block_size (11), clahe_clip (1.0),
                    # denoise_sigma (1.5) / denoise_min_noise_dn (0.8): Gaussian pre-filter only on noisy views,
                    # lr_check, ... (measured in bench/realism.py -> sgbm_candidates)
  torchscript:
    weights: ""     # e.g. weights/stereo_anything.ts ; its sha256 enters the cache key
    disparity_sign: 1   # 1: the net returns disparity x_left - x_right (> 0); -1: it returns the left-to-right
                        # x-flow (RAFT-Stereo's own forward: -disparity). Mostly negative output stops with an error.
    input_scale: 1.0    # the forward takes RGB in [0, input_scale]: 1 for most exports, 255 for RAFT-Stereo's and
                        # IGEV's own forwards (they compute 2 * (x / 255) - 1 themselves)
  scale: 1          # match the raw pair rectified at scale x the working size, reduce depth to the working grid
                    # (1 = the stored working pair; 2-4 cut SGBM AbsRel 2-5x, bench/results/stereo_scale.json)
  reduce: {}        # endo3r.backends.stereo_depth.ReduceParams: min_valid_fraction (0.5), max_rel_spread (0.05)
runtime:
  device: cpu       # never part of the cache key
  threads: 2        # SGBM frames in parallel
