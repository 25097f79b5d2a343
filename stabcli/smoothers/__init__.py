"""Every smoothing method behind one interface (base), listed once (registry).

filters (none, the Kalman filters, Butterworth, moving average, Gaussian), l1 (L1-optimal), subspace.
"""
