"""Orchestration: stage and method declarations, parameters, the plan, the cache, runs
and batches. Nothing here knows a particular stage or method."""
