"""The classical half of hybrid-vio: IMU preintegration and relative-pose factors in a fixed-lag iSAM2 window.

gtsam + numpy only (never torch or hybrid_vio). Modules:
    config        EstimatorConfig, ImuNoiseConfig (frozen dataclasses; YAML in configs/graph/)
    imu           ImuBuffer, preintegrate (midpoint rule), make_params, dead_reckon
    measurements  camera_to_body (adjoint), the chi-square gate's maths
    estimator     SlidingWindowEstimator, RelativePose, FrameEstimate
    initialization  starting without ground truth: stillness, the still start, the moving start's alignment
Nothing is imported here, so that `import graph.config` does not load gtsam.
"""
