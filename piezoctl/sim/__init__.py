"""The simulation: the fused closed loop, tracking runs and their metrics, their run folders."""
