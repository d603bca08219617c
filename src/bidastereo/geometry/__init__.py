"""Stereo geometry: a rig's calibration (:mod:`.calibration`, with the readers of the files people
have), the rectification of its frames (:mod:`.rectification`), and the check that an input is
rectified (:mod:`.rectification_check`, whose feature matching the rectification estimate uses),
and the point cloud that back-projection gives (:mod:`.point_cloud`).

It may import the package's root utilities (``atomic`` to write calibrations, ``arrays``, ``errors``);
never ``io``, whose readers rectify with it (``open_stereo(..., calibration=...)``), nor the inference
engine, training or the applications.
"""
