# The identified model of eq 4 (also eq 60's simulation plant, the virtual stage's default;
# the hardware config's nominal model): x'' + a1 x' + a2 x = b u, with x in sensor volts
# (1 V = 10 µm) and u the amplifier input in V.  Same format as the model.yaml
# that `piezoctl identify` writes (which adds a1_se, a2_se, b_se, fit_percent, ...).
# Refer to it from a config with:   model: models/paper-eq4.yaml
a1: 1.65e3                  # damping, 1/s
a2: 5.19e5                  # stiffness, 1/s^2
b: 5.53e5                   # input gain, sensor V/s^2 per V
delay_s: 0                  # input delay, s
order: 2                    # poles
zeros: 0
data: 'the paper, eq 4: 0.1 V swept sine, MATLAB System Identification Toolbox'
