"""GTSAM factors and noise models built from arrays of learned measurements and covariances.

Imports only GTSAM and numpy (GTSAM inside the modules that use it).
"""
