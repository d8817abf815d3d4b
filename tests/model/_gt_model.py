"""A stand-in for `Endo3R` inside a `Reconstructor` whose pointmaps are known: the loop's cameras, depth and
outputs can then be checked against ground truth."""

from types import SimpleNamespace

import numpy as np
import torch

from endo3r.model.endo3r import StepOutput, StreamState


class GroundTruthModel(torch.nn.Module):
    """The pointmap of stream index i is `pts[i]` ((N, H, W, 3), world coordinates) whatever the image, reference
    and target branch alike, with a known confidence; it writes nothing to the memory."""

    def __init__(self, pts: np.ndarray, conf: float | np.ndarray = 3.0):
        """pts: (N, H, W, 3) world pointmaps. conf: one confidence for every pixel, or (N, H, W) per frame."""
        super().__init__()
        self.cfg = SimpleNamespace(img_size=tuple(pts.shape[1:3]))
        self.pts = torch.from_numpy(pts)
        self.conf = torch.broadcast_to(torch.as_tensor(conf, dtype=torch.float32), pts.shape[:3]).clone()

    def init_stream(self, policy):
        policy.reset()
        return StreamState(policy=policy)

    def stream_step(self, state, img, image_uint8=None, valid=None):
        i = state.next_index
        state.next_index += 1
        if i == 0:
            return None
        state.last_target = {"index": i, "pts3d": self.pts[i][None], "conf": self.conf[i][None]}
        return StepOutput(i - 1, self.pts[i - 1][None], self.conf[i - 1][None], self.pts[i][None], self.conf[i][None])
