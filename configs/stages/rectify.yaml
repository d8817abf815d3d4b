# Stage `rectify` (stages/rectify.py): raw frames -> working resolution; stereo pairs rectified with OpenCV.
params:
  width: 320        # working size (W x H): multiples of 16 (the model's patch; RAFT pads to 8 itself)
  height: 256
  alpha: 0.0        # cv2.stereoRectify free scaling: 0 = only valid pixels (no black borders)
  fov: true         # leave the detected field of view (dark surround connected to the border) out of valid_area
  dark_dn: 28.0     # endo3r.backends.fov.FovParams: grey level below which a pixel is unlit in every frame
  blur_px: 5        #   box blur (odd px) before the threshold
  margin_px: 2      #   the inside is eroded by this much (blur_px // 2 undoes the blur's spread)
  min_outside_fraction: 0.002   # less outside than this = no surround (all inside)
  min_inside_fraction: 0.05     # less inside than this = too dark to tell (all inside, with a warning)
  blank_spread_dn: 8.0          # frames spreading fewer grey levels (no signal, a flash) are skipped
