"""The controllers (SMC, ASMC), what the controller sees (``sensing``) and what the drive
gives (``actuation``) in a non-ideal world, the plant integrators and the per-rollout
metrics."""
