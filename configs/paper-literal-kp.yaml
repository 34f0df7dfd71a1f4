# piezoctl: the paper's set-up with Table 1's kp taken LITERALLY.
#
# Identical to configs/paper.yaml except for the proposed gain set's
# learning_law: literal, i.e. the learning update as printed in eq 34,
# f̂_k = Sat_ρ(f̂_{k-N}) - kp·r_k, which puts kp·kq = 114 000 on r within one
# sample.  At ΔT = 1e-4 s this is UNSTABLE: the per-sample closed loop has
# spectral radius ≈ 5.32 on the nominal model and 5.22 on the stage's plant (the
# literal form is stable only up to kp·kq of about 12 000, see `piezoctl check`).
# It is kept to show that: `piezoctl check configs/paper-literal-kp.yaml`
# reports proposed UNSTABLE and exits 1, and `simulate` warns and runs away.
# Use configs/paper.yaml (learning_law: continuous) for real runs.
#
# piezoctl: the set-up of the paper (Sections 5 and 6.1, Table 1, eq 4).
#
# Units: positions in µm, voltages in V, times in s, angular velocities in
# rad/s.  Model coefficients are in sensor volts (1 V = 10 µm), as identified
# in eq 4.  Every section and key is optional; an omitted one takes the same
# value as written here.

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
  proposed: {lambda: 90, alpha: 4130, k1: 530, kp: 6000, kq: 19, rho: 1.0e5, learning_law: literal}
                            # eq 17-23, 34-35; kq dimensionless, ρ sensor V/s (saturation of f̂)
                            # literal: f̂ -= kp r as printed (unstable here); paper.yaml uses continuous: f̂ -= kp ΔT r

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
