"""Checkpoints shipped inside the package (see :mod:`bidastereo.hub`).

``bidastereo-compact.safetensors`` and ``bidastereo-fast.safetensors`` are written here by the
training code (:func:`bidastereo.weights.save_trained_weights`) and shipped as package data.
"""
