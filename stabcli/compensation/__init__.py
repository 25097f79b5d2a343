"""Phase 3 of the paper: motion compensation.

warping (crop budget, crop zoom, the correction C = N^-1 M, the warps), compositing (the side-by-side frame).
"""
