"""Stereo geometry: a rig's calibration, the rectification of its frames, and the check that the
input is rectified (with the feature matching the two share).

It may import ``io`` (to read and write calibrations, point clouds), ``ops`` and ``errors``;
never the inference engine, training or the applications.
"""
