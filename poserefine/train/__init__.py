"""Stage-1 training of the Self6D network (synthetic RGB): loop with DDP, resume and curves; held-out evaluation."""

from ..eval.network_eval import evaluate
from .loop import TrainConfig, lr_at, train

__all__ = ["TrainConfig", "train", "lr_at", "evaluate"]
