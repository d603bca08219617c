"""The inference engine: from checked frames to disparity, window by window.

The settings of a prediction and their defaults (:mod:`.settings`), the temporal windows a video
is cut into (:mod:`.schedule`), the checks of the frames users pass (:mod:`.inputs`), the run over
a video in bounded memory (:mod:`.streaming`), frames pushed one at a time (:mod:`.online`), and
the protocol of what may run a window's network instead of PyTorch (:mod:`.window_engine`). It may
import the network, the flow backends, ``ops``, ``precision``, ``typing`` and ``errors``; never
geometry, export, training or the applications, which build on it.
"""
