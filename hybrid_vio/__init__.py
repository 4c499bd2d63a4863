"""hybrid-vio: EMA-VIO learned visual-inertial odometry fused with a GTSAM sliding-window backend.

Layers: `network/` (PyTorch only) and `graph/` (gtsam + numpy only) never import each other or this package;
`hybrid_vio/` is the application: data, geometry, evaluation, the pipeline that wires both, and the CLI.
"""
from hybrid_vio.errors import HybridVioError

__version__ = "0.1.0"
__all__ = ["HybridVioError", "__version__"]
