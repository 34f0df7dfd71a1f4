# piezoctl: the set-up of the paper (Sections 5 and 6.1, Table 1, eq 4).
#
# Units: positions in µm, voltages in V, times in s, angular velocities in
# rad/s.  Model coefficients are in sensor volts (1 V = 10 µm), as identified
# in eq 4.  Every section and key is optional; an omitted one takes the same
# value as written here.
#
# Section 5's mismatch as eq 60 states it: the virtual stage (the plant) has the
# identified a1 = 1.65e3 of eq 4, and the controllers' nominal model uses the
# "error parameter a1 = 6.50e2" to simulate the unmodeled uncertainty.  The
# other reading (nominal 1650, plant 650) is configs/paper-reversed-mismatch.yaml.

dt_s: 1.0e-4                # sampling period ΔT, s (10 kHz)

model:                      # the controllers' nominal model: x'' + a1 x' + a2 x = b u (x in sensor V)
  a1: 6.50e2                # damping, 1/s: Section 5's "error parameter a1 = 6.50e2" (eq 60)
  a2: 5.19e5                # stiffness, 1/s^2 (eq 4)
  b: 5.53e5                 # input gain, sensor V/s^2 per amplifier-input V (eq 4)
  # on hardware use the identified model instead: model: models/paper-eq4.yaml
  # (configs/hardware.yaml), or identify's own: model: runs/id/model.yaml

gains:                      # Table 1; an entry may instead be a file, e.g. proposed: gains/table1-proposed.yaml
  emk:      {lambda: 90, alpha: 4130}                     # eq 61; λ 1/s, α 1/s
  observer: {lambda: 90, alpha: 4130, k1: 530}            # eq 62 with observer eq 22-23; k1 1/s
  proposed: {lambda: 90, alpha: 4130, k1: 530, kp: 6000, kq: 19, rho: 1.0e5, learning_law: continuous}
                            # eq 17-23, 34-35; kq dimensionless, ρ sensor V/s (saturation of f̂)

reference:                  # x_d(t) = offset + trip/2 (1 - cos ωt)
  shape: sine
  trip_um: 90               # peak-to-peak travel, µm
  offset_um: 0              # lowest point, µm
  omega_rad_s: [10, 30, 50] # one run per angular velocity, rad/s
  duration_s: 5             # length of each run, s

stage:                      # the embedded virtual P-517.3CD stage with E-505 amplifier
  model: {a1: 1.65e3, a2: 5.19e5, b: 5.53e5}    # true plant: eq 60 (the identified eq 4)
  drift:                    # thermal drift d(t) = offset + amplitude sin(omega t) on x'', sensor V/s^2
    offset: 1.0e5           # V/s^2
    amplitude: 3.0e3        # V/s^2
    omega_rad_s: 1.0e-3     # rad/s
  hysteresis:               # Prandtl-Ishlinskii input hysteresis
    operators: 12           # play operators besides the linear term
    loop_width_frac: 0.13   # loop width / output range (0 disables hysteresis)
    max_threshold_frac: 0.9 # largest play threshold / input half-span
    design_trip_um: 90      # output trip at which the loop has that width, µm
  noise_v: 1.0e-3           # sensor noise, V rms (1 mV ≈ 10 nm)
  seed: 0                   # noise generator seed
  adc_bits: 16              # sensor ADC resolution, bits (0 = no quantization)
  adc_range_v: [-10, 10]    # ADC input range, V
  dac_bits: 16              # control DAC resolution, bits (0 = no quantization)
  dac_range_v: [-10, 10]    # DAC output range, V
  amplifier_input_v: [-2, 12]   # E-505 input range, V; the input is clamped to it
  travel_um: [0, 100]       # stage travel, µm; the reference must lie inside it

calibration:                # static-hysteresis calibration, eq 5-7
  omega_rad_s: 1            # open-loop sinusoid, rad/s
  periods: 5                # periods run; the first (virgin curve) is discarded, the other 4 averaged
  include_drift: false      # drift off during calibration (see CalibrationConfig)
  tolerance_um: 0.05        # how closely the output must span the trip, µm
  feedforward: calibrated   # eq 20's table: calibrated (cached) | off | path/to/hysteresis.h5

identification:             # piezoctl identify: 0.1 V swept sine (Section 2.1)
  amplitude_v: 0.1          # peak, V (0.2 V peak-to-peak)
  offset_v: 4.0             # operating point, amplifier-input V
  band_hz: [1, 2000]        # sweep and fit band, Hz
  duration_s: 20            # logarithmic chirp length, s
  settle_s: 0.5             # hold at the operating point first, s
  segment_s: 0              # Welch segment, s (0: 3/band_hz[0], power of 2)
  order: 2                  # poles (2: eq 4)
  zeros: 0
  delay_s: 0                # input delay, s (fixed, or start value)
  fit_delay: false          # estimate the delay (use on hardware: 1-sample latency)
  min_coherence: 0.5        # points below are left out
  min_coverage: 0.5         # coherent share of the band (log scale) needed
