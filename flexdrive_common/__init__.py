"""Code shared by the plant and the controller: the chain's linear model and the errors.

This package travels inside both FMUs (it knows nothing of FMI) and is importable
on its own, so the plant, the estimator and the tests build the chain one way.
"""
