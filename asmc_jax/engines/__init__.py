"""The engines that run closed loops: their options (``config``), the engine table
(``table``: which engines exist, what each runs, what ``"auto"`` picks), ``simulate``,
the XLA engine (``xla``) and the fused engine (``fused``).
"""
