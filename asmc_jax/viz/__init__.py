"""Figures and animations of rollouts and sweeps (matplotlib, MuJoCo rendering)."""
