"""The controllers (SMC, ASMC), the plant integrators and the per-rollout metrics."""
