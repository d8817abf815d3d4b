"""Endo3R losses: the named terms (L_conf, L_Dflow, L_dep) and the criterion that masks and weights them."""

from endo3r.losses.camera_fit import CameraFit, estimate_K, fit_T_cw
from endo3r.losses.criterion import DEFAULT_WEIGHTS, TERMS, Criterion, LossOptions
from endo3r.losses.terms import conf_loss, depth_loss, flow_loss, gradient_matching, gt_pointmaps, predicted_depth

__all__ = [
    "CameraFit",
    "DEFAULT_WEIGHTS",
    "TERMS",
    "Criterion",
    "LossOptions",
    "conf_loss",
    "depth_loss",
    "estimate_K",
    "fit_T_cw",
    "flow_loss",
    "gradient_matching",
    "gt_pointmaps",
    "predicted_depth",
]
