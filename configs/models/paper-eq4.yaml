# Nominal model of eq 4: x'' + a1 x' + a2 x = b u, with x in sensor volts
# (1 V = 10 µm) and u the amplifier input in V.
# Refer to it from a config with:   model: models/paper-eq4.yaml
a1: 1.65e3                  # damping, 1/s
a2: 5.19e5                  # stiffness, 1/s^2
b: 5.53e5                   # input gain, sensor V/s^2 per V
