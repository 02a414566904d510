"""Live views of estimates, reaches and recordings (optional extra ``viz``: rerun-sdk).

Imports only `hapticpose.data` and numpy; the viewer SDK is imported when a view is opened.
"""
