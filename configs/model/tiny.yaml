# Same classes as full.yaml at toy size: tests and the CPU demo (random weights, 64x80 images).
img_size: [64, 80]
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
