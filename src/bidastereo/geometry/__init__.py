"""Stereo geometry: a rig's calibration (:mod:`.calibration`, with the readers of the files people
have), the rectification of its frames (:mod:`.rectification`), and the check that an input is
rectified (:mod:`.rectification_check`, whose feature matching the rectification estimate uses).

It may import ``io`` (to read and write calibrations and point clouds) and ``errors``; never the
inference engine, training or the applications.
"""
