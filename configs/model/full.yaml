# DUSt3R ViT-L encoder / ViT-B decoders / DPT heads + Spann3R memory modules: loads dust3r, monst3r, spann3r, endo3r.
img_size: [256, 320]
patch_size: 16
enc_embed_dim: 1024
enc_depth: 24
enc_num_heads: 16
dec_embed_dim: 768
dec_depth: 12
dec_num_heads: 12
mlp_ratio: 4.0
rope_base: 100.0
value_depth: 6
value_num_heads: 16
mem_dropout: 0.15
head:
  hooks: [0, 6, 9, 12]
  layer_dims: [96, 192, 384, 768]
  feature_dim: 256
  last_dim: 128
  out_channels: 4
