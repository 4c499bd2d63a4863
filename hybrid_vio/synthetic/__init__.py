"""Synthetic visual-inertial sequences: continuous-time motion, IMU simulation, a ray-cast textured world, hard
conditions and sensor faults, written in the KITTI odometry layout (`hybrid_vio.datasets.kitti`).

Modules: `config` (frozen config dataclasses), `motion` (continuous-time motion and its generators), `imu_sim`
(specific force and angular rate with noise), `world` (the scene: ground, buildings, objects, lane markings),
`render` (per-pixel ray casting with procedural textures), `conditions` (light, wet ground, flicker, faults),
`generate` (whole sequences and datasets, including KITTI ground-truth motion with the real IMU).
Only numpy, scipy and OpenCV are used here.
"""
