# Fine-tuning on your own surgical videos (configs/datasets/videos.yaml: every video under $ENDO3R_RAW/videos),
# self-supervised only (L_Dflow + L_dep). Train it with exp=finetune_videos (configs/train/finetune_videos.yaml).
datasets:
  - {name: videos, weight: 1.0}
params:
  pack:
    clip_len: 8             # frames per training sample (as the hybrid mix)
    stride: 1               # frame step inside a clip (raise it, or source.options.stride, for slow-moving scopes)
