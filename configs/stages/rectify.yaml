# Stage `rectify` (stages/rectify.py): raw frames -> working resolution; stereo pairs rectified with OpenCV.
params:
  width: 320        # working size (W x H): multiples of 16 for the model, of 8 for RAFT
  height: 256
  alpha: 0.0        # cv2.stereoRectify free scaling: 0 = only valid pixels (no black borders)
