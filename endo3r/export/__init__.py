"""Writers of reconstruction outputs: the reconstruction folder itself, frame by frame (`writer`: depth maps,
trajectory, K, fused point cloud, meta.json), PLY point clouds (`ply`), trajectory figures (`plot`), checkpoint
conversion (`checkpoint`), and exports of a reconstruction folder for downstream 3D Gaussian splatting / NeRF tools:
a COLMAP sparse model (`colmap`), a nerfstudio transforms.json (`nerfstudio`) and the CLI over both (`scene`,
which also hands a field-of-view mask on to both as mask PNGs)."""
