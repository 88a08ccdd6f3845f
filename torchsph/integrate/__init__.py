"""Integrators, the time-step rule, the loop and its policies, batched runs, and ``build_step``."""
