"""Phase 1 of the paper (section 2): inter-frame motion estimation.

features (KLT, ORB, SIFT) -> estimation (photometric RANSAC, statuses) -> geometry (Similarity and the
pixel conventions every module uses).
"""
