"""Evaluation: the paper's protocol on the test frames (:func:`evaluate_run`), the
truth-based metrics of studio subjects, figures, and the paper's experiments (a) to (f).
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "EvalSettings": "dhmlite.evaluate.protocol",
    "Evaluation": "dhmlite.evaluate.protocol",
    "evaluate_run": "dhmlite.evaluate.protocol",
    "ExperimentSettings": "dhmlite.evaluate.experiments",
    "run_experiments": "dhmlite.evaluate.experiments",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
