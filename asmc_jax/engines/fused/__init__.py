"""The fused engine: the closed-loop step as one kernel per rollout (``step``), its
kernels, discrete adjoints and public call (``engine``).
"""
