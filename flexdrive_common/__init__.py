"""Code shared by the plant and the controller, travelling inside both FMUs.

``chain`` (the chain's linear model) and ``errors`` (the one exception hierarchy) know
nothing of FMI and are importable on their own, so the plant, the estimator and the
tests build the chain one way. ``fmu_facade`` is the FMI glue of both facades (it
imports pythonfmu); ``pythonfmu_workarounds`` holds every work-around for PythonFMU's
defects, the FMU's and the host's (plain Python: the harness imports it too).
"""
