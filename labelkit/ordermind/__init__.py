"""The reference OrderMind model, its trainer and its predictor (needs the ``torch`` extra).

Entry points for the CLI: ``train``, ``predict``, ``evaluate``; the closed-loop
evaluator uses ``OrderMindPolicy``. See ``model.py`` for the architecture.
"""

from labelkit.ordermind.data import DataConfig
from labelkit.ordermind.model import OrderMind, OrderMindConfig, PrivilegedOrderMind, build_model
from labelkit.ordermind.predict import EvalResult, OrderMindPolicy, Prediction, evaluate, predict
from labelkit.ordermind.train import TrainConfig, TrainResult, load_checkpoint, train

__all__ = [
    "DataConfig", "EvalResult", "OrderMind", "OrderMindConfig", "OrderMindPolicy", "Prediction",
    "PrivilegedOrderMind", "TrainConfig", "TrainResult", "build_model", "evaluate",
    "load_checkpoint", "predict", "train",
]  # fmt: skip
