"""RECO: region-aware compensation for extrinsic perturbations in roadside 3D detection."""

__version__ = "0.1.0"
