"""The reference OrderMind model, its trainer and its predictor (needs the ``torch`` extra).

Entry points for the CLI: ``train``, ``predict``, ``evaluate``; the closed-loop
evaluator uses ``OrderMindPolicy``. See ``model.py`` for the architecture.
"""

from labelkit.ordermind.checkpoint import load_checkpoint
from labelkit.ordermind.data import DataConfig
from labelkit.ordermind.evaluation import EvalResult, evaluate
from labelkit.ordermind.model import OrderMind, OrderMindConfig, PrivilegedOrderMind, build_model
from labelkit.ordermind.policy import OrderMindPolicy
from labelkit.ordermind.predict import Prediction, predict
from labelkit.ordermind.run_log import TrainResult
from labelkit.ordermind.train import train
from labelkit.ordermind.train_config import TrainConfig

__all__ = [
    "DataConfig", "EvalResult", "OrderMind", "OrderMindConfig", "OrderMindPolicy", "Prediction",
    "PrivilegedOrderMind", "TrainConfig", "TrainResult", "build_model", "evaluate",
    "load_checkpoint", "predict", "train",
]  # fmt: skip
