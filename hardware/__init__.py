"""hardware: the robot side of paco-jax. Imports no JAX at run time on the robot.

Owns the numpy port of every `paco_jax` function on the control path (`shield_np`, `admittance_np`), kept
in parity with the JAX code by tests; the AUBO-i5 / KWR75B drivers, the 250 Hz loop and the digital twin
arrive with their issue.
"""
