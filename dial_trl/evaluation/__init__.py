"""Evaluation: standard-RFS metrics on the pool, best-of-K ceilings, diversity, tables and plots."""
