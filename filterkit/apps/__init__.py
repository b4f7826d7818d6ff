"""Applications built on the library: the BROAD IMU benchmark and the simulated soft robot.

They depend on everything below them (the core, the learned parts, training, α-MDF); nothing
in the library imports them except the command line (the layer contracts in setup.cfg)."""
