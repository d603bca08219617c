"""Adaptation to the user's own footage, without ground truth (docs/adaptation.md).

A network trained on other scenes is fine-tuned on crops of the footage it will run on, with
losses that need no ground truth (:mod:`.losses`: photometric reconstruction, a classical
matcher's confident disparities as proxy labels (:mod:`.proxy`), edge-aware smoothness,
temporal consistency along the optical flow, and an anchor to the starting model's output).
:mod:`.footage` holds the frames and cuts the crops; :mod:`.run` trains through
:mod:`bidastereo.training`'s loop, so a run checkpoints and resumes exactly as training does.
The front door is :meth:`bidastereo.StereoVideoModel.adapt` (and ``bidastereo adapt``).

This package may import the network, the flow backends, the operations and the training loop;
it never imports :mod:`bidastereo.model`, which imports it.
"""

from .footage import AdaptBatch, Footage, FootageCrops
from .run import AdaptOptions, Adaptation, AdaptationObjective, LabelledFootage, adapt_network, prepare_footage

__all__ = [
    "AdaptBatch",
    "AdaptOptions",
    "Adaptation",
    "AdaptationObjective",
    "Footage",
    "FootageCrops",
    "LabelledFootage",
    "adapt_network",
    "prepare_footage",
]
