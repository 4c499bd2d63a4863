"""The EMA-VIO network in PyTorch (imports only torch, numpy and the standard library).

config.py (ModelConfig and its parts), geometry.py (pose 6-vectors, Euler angles, SE(3) composition),
visual_encoder.py (Eq. 1), inertial_encoder.py (Eqs. 2-3), fusion.py (Eqs. 4-9), pose_regressor.py (Eq. 10),
model.py (VioNet), loss.py (Eqs. 11-15 + Gaussian NLL), stats.py (parameters and MACs per block).
"""
