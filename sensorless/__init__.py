"""The sensorless controller of a flexible drive, as a pipeline of plain-Python blocks
(no FMI; the FMU's facade is ``fmu_src/SensorlessPID.py``).

A sample passes, in order:

1. :mod:`sensorless.measurement`: the count angle and the reflected torque (Eq. 7-8);
2. during identification :mod:`sensorless.experiments` (which record; driven through
   :mod:`sensorless.excitation`) and then :mod:`sensorless.fits` (pure functions of
   the records) -> :mod:`sensorless.estimates` -> :class:`sensorless.model.IdentifiedModel`;
3. in control :mod:`sensorless.observers` (Kalman, :mod:`sensorless.kalman`; the
   paper's recursive chain, :mod:`sensorless.recursive`) on the one discretisation of
   :mod:`sensorless.model`;
4. a control law (:mod:`sensorless.laws`: Eq. 22 as printed; the product's law,
   :mod:`sensorless.damped_pid`, with :mod:`sensorless.trajectories` and
   :mod:`sensorless.feedforward`);
5. :mod:`sensorless.supervisor`: the phase machine only.

Configuration: :mod:`sensorless.config`, one section per block.
"""
