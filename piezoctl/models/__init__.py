"""Physics: the second-order piezo model, play-operator hysteresis, the virtual stage."""
