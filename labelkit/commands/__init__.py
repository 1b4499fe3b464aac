"""The sub-commands behind ``labelkit.cli``: parse arguments into configs, run, summarise.

``cli`` calls ``cmd_NAME`` of this package for the command NAME (``cmd_stage`` for a stage
command); they live by job: ``run`` (stage commands, ``build``, ``eval``, ``study``),
``training`` (``train``, ``predict``) and ``folders`` (``show``, ``view``, ``info``), with
``common`` the checks they share.

Heavy modules (pybullet scenes, torch, ray, httpx engines) are imported inside the
command that needs them, so ``labelkit info`` stays instant and a rendering-only
install never imports torch.
"""

from labelkit.commands.folders import cmd_info, cmd_show, cmd_view
from labelkit.commands.run import cmd_build, cmd_eval, cmd_stage, cmd_study
from labelkit.commands.training import cmd_predict, cmd_train

__all__ = [
    "cmd_build",
    "cmd_eval",
    "cmd_info",
    "cmd_predict",
    "cmd_show",
    "cmd_stage",
    "cmd_study",
    "cmd_train",
    "cmd_view",
]
