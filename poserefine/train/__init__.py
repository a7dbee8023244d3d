"""Stage-1 training of the Self6D network (synthetic RGB): loop with DDP, resume and curves; held-out evaluation.

Stage-2 fine-tuning is :mod:`poserefine.train.finetune`; what both loops share at run time is
:mod:`poserefine.train.runtime`.
"""

from ..eval.network_eval import evaluate_network
from .loop import TrainConfig, train
from .runtime import lr_at

__all__ = ["TrainConfig", "train", "lr_at", "evaluate_network"]
