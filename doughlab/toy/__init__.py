"""Toy studies: explicit vs implicit BC on a step function, a multi-valued map and N-D particle reaching.

``tasks.make_task(name)`` builds the data, ``study.run_study(name)`` trains every policy kind on it and
``study.plot_study`` draws the fitted functions (CLI: ``doughlab toy --task ...``).
"""

from doughlab.toy.study import ToySettings, plot_study, run_study, write_json
from doughlab.toy.tasks import TASKS, ToyData, evaluate_predictions, make_task

__all__ = ["TASKS", "ToyData", "ToySettings", "evaluate_predictions", "make_task", "plot_study", "run_study",
           "write_json"]
