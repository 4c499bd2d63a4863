"""hybrid-vio: EMA-VIO learned visual-inertial odometry fused with a GTSAM sliding-window backend.

Layers: `network/` (PyTorch only) and `graph/` (gtsam + numpy only) never import each other or this package;
`hybrid_vio/` is the application: data, geometry, evaluation, the pipeline that wires both, and the CLI.
`hybrid_vio.OnlineVio` is the streaming API (`hybrid_vio.online`), imported on first use so that
`import hybrid_vio` stays light.
"""
from hybrid_vio.errors import GraphDiverged, HybridVioError, StartRefused

__version__ = "0.1.0"
__all__ = ["GraphDiverged", "HybridVioError", "KnownStart", "OnlineVio", "StartRefused", "VioEstimate", "__version__"]
_ONLINE = ("KnownStart", "OnlineVio", "VioEstimate")


def __getattr__(name: str):
    if name in _ONLINE:
        from hybrid_vio import online
        return getattr(online, name)
    raise AttributeError(f"module 'hybrid_vio' has no attribute {name!r}")
