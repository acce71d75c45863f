"""Evaluation: the paper's protocol on the test frames (:func:`evaluate_run`), the
truth-based metrics of studio subjects, figures, and the paper's experiments (a) to (f).
"""

from dhmlite._lazy import lazy_exports

_EXPORTS = {
    "dhmlite.evaluate.experiments": ("ExperimentSettings", "run_experiments"),
    "dhmlite.evaluate.protocol": ("EvalSettings", "Evaluation", "evaluate_run"),
}  # fmt: skip
__all__ = sorted(n for names in _EXPORTS.values() for n in names)
__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
