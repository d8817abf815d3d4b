"""Backends against the synthetic generator's exact ground truth (the issue-4 accuracy criteria)."""

import numpy as np
import pytest
from test_backends_rectify import vertical_disparity

from endo3r.backends.optical_flow import make_flow_backend
from endo3r.backends.rectify import Rectifier
from endo3r.backends.stereo_depth import make_stereo_backend, textbook_sgbm
from endo3r.data.synthetic import SyntheticConfig, generate


@pytest.fixture(scope="module")
def clip():
    return generate(SyntheticConfig(num_frames=2, width=320, height=256, seed=0))


@pytest.fixture(scope="module")
def rectified(clip):
    rect = Rectifier(clip.stereo)
    pairs = [rect.rectify_pair(clip.left[i], clip.right[i]) for i in range(len(clip))]
    gts = [rect.rectify_depth(clip.depth[i], clip.K, clip.stereo.dist_left) for i in range(len(clip))]
    return rect, pairs, gts


def test_rectify_vertical_disparity(rectified):
    rect, pairs, _ = rectified
    dy = vertical_disparity(*pairs[0], rect.valid_left)
    print(f"synthetic: vertical disparity after rectify mean {dy.mean():.3f} px (n={dy.size})")
    assert dy.mean() < 0.5


def test_sgbm_absrel_coverage_and_textbook(clip, rectified):
    rect, pairs, gts = rectified
    f, B = rect.K_rect[0, 0], rect.baseline_mm
    sgbm = make_stereo_backend("sgbm")
    for i, ((left, right), gt) in enumerate(zip(pairs, gts)):
        tissue = (gt > 0) & rect.valid_left
        # Tissue only: the instrument is not tissue (its mask lives on the raw grid; move it like depth).
        instrument = rect.rectify_depth(clip.dynamic[i].astype(np.float32)) > 0
        tissue &= ~instrument
        res = sgbm(left, right, f, B, mask=rect.valid_left)
        m = res.valid & tissue
        ours = np.mean(np.abs(res.depth_mm[m] - gt[m]) / gt[m])
        cov = m.sum() / tissue.sum()
        d = textbook_sgbm(left, right)
        mt = (d > 0) & tissue
        tb = np.mean(np.abs(f * B / d[mt] - gt[mt]) / gt[mt])
        tb_cov = mt.sum() / tissue.sum()
        print(f"frame {i}: SGBM ours AbsRel {ours:.4f} cov {cov:.3f} | textbook AbsRel {tb:.4f} cov {tb_cov:.3f}")
        assert ours < 0.06 and cov > 0.6
        assert ours <= tb


def test_dis_epe_and_occlusions(clip):
    occ = clip.occlusion[0]
    pr = make_flow_backend("dis").pair(clip.left[0], clip.left[1])
    epe = np.linalg.norm(pr.fwd - clip.flow_fwd[0], axis=-1)
    caught = (~pr.valid_fwd[occ]).mean()
    print(f"synthetic: DIS EPE unoccluded {epe[~occ].mean():.3f} px, occlusions caught {caught:.3f} of {occ.sum()}")
    assert epe[~occ].mean() < 1.5
    assert caught > 0.7


def test_dis_occlusions_caught_on_every_pair_of_a_longer_clip():
    # Frame 0 alone is an easy pair; later pairs (instrument entering) are where a coarse flow misses occlusions.
    clip = generate(SyntheticConfig(num_frames=7, width=320, height=256, seed=0))
    dis = make_flow_backend("dis")
    for i in range(len(clip) - 1):
        occ = clip.occlusion[i]
        pr = dis.pair(clip.left[i], clip.left[i + 1])
        epe = np.linalg.norm(pr.fwd - clip.flow_fwd[i], axis=-1)[~occ].mean()
        caught = (~pr.valid_fwd[occ]).mean()
        kept = pr.valid_fwd[~occ].mean()
        print(f"pair {i}: EPE {epe:.3f} px, occlusions caught {caught:.3f}, unoccluded kept {kept:.3f}")
        assert epe < 1.5 and caught > 0.7 and kept > 0.85
