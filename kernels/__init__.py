"""Warp side of tow3d_warp: ``@wp.kernel`` / ``@wp.func`` code and thin launch helpers on ``wp.array``s.

No torch here. Installed as ``tow3d_warp.kernels``. One module per op family keeps compilation to a few modules.
"""
