# tiny.yaml at 128x160 (H, W): 8x10 = 80 tokens a frame instead of 20, so 2 px of flow is an eighth of a token, not a
# quarter. Weights: configs/train/demo160.yaml fine-tunes the shipped 80x64 ones here (RoPE positions, so every
# tensor keeps its shape); used by bench/memory_ablation.py --model tiny160 and the demo's model=tiny160.
img_size: [128, 160]
patch_size: 16
enc_embed_dim: 64
enc_depth: 2
enc_num_heads: 2
dec_embed_dim: 48
dec_depth: 2
dec_num_heads: 2
mlp_ratio: 4.0
rope_base: 100.0
value_depth: 1
value_num_heads: 2
mem_dropout: 0.15
head:
  hooks: [0, 1, 2, 2]
  layer_dims: [8, 16, 24, 32]
  feature_dim: 16
  last_dim: 8
  out_channels: 4
