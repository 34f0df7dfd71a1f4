"""Single experiments on any device: calibration (eq 5-7), identification and the stability check."""
