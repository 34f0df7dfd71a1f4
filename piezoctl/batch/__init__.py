"""Batch work: compare sweeps, their plans, executors and gain tuning."""
