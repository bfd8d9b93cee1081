"""tow3d_warp: interactive point-based mesh editing on 3D generators (ToW3D), with Warp kernels bridged to torch."""

__version__ = "0.1.0"
