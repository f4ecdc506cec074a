"""The controllers (SMC, ASMC), what the controller sees (``sensing``) and what the drive
gives (``actuation``) in a non-ideal world, the plant integrators, the per-rollout
metrics and the starting gains of a new arm (``starting_gains``)."""
