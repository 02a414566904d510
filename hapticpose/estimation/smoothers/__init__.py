"""Smoothers: batch Levenberg–Marquardt over an episode and the online fixed-lag smoother."""
