# piezoctl: Section 5's simulation, reproduced as far as the paper describes it.
#
# Eq 60: the plant x'' + a1 x' + a2 x = b u + h + d with the identified a1 = 1.65e3,
# a2 = 5.19e5, b = 5.53e5, the thermal drift d(t) = 1e5 + 3e3 sin(0.001 t) (a large
# initial step), and the controllers' nominal model with the "error parameter"
# a1 = 6.50e2.  The paper computes the plant's h by eq 6 from the off-line data, so
# its feedforward cancels h exactly; the equivalent here is a stage without
# hysteresis and no feedforward (h = 0 on both sides).  The paper states no sensor
# noise, no converters and no amplifier limit, so there are none here.
#
#   piezoctl compare configs/paper-section5.yaml        # beside the paper's Section 5 numbers
#
# Everything not given here is configs/paper.yaml's (Table 1 gains, 90 µm sine at
# 10, 30, 50 rad/s for 5 s, ΔT = 1e-4 s).

model: {a1: 6.50e2, a2: 5.19e5, b: 5.53e5}     # nominal: eq 60's error parameter a1 = 650

stage:
  model: {a1: 1.65e3, a2: 5.19e5, b: 5.53e5}   # plant: eq 60
  drift: {offset: 1.0e5, amplitude: 3.0e3, omega_rad_s: 1.0e-3}   # eq 60's d(t), V/s^2
  hysteresis: {loop_width_frac: 0}             # h cancelled exactly: no hysteresis ...
  noise_v: 0                                   # no sensor noise
  adc_bits: 0                                  # no quantisation
  dac_bits: 0
  adc_range_v: [-1000, 1000]                   # and no converter or amplifier limits
  dac_range_v: [-1000, 1000]
  amplifier_input_v: [-1000, 1000]

calibration:
  feedforward: off                             # ... and no feedforward (u2 = 0)
